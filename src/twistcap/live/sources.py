"""Where live frames come from: a RealSense, OpenCV cameras (two, or one side-by-side stereo device), or a
recording replayed on a clock. Each source runs a thread of its own that puts every frame into a
:class:`~twistcap.live.slot.LatestSlot` as it arrives, and hands it to a recorder tap first."""

from __future__ import annotations

import contextlib
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError
from ..types import CameraModel, Frame
from .slot import Captured, LatestSlot

Tap = Callable[[Captured], None]


class Source:
    """A live source of frames. Subclasses fill in :meth:`_run` (the capture thread's loop)."""

    kind = "?"
    camera: CameraModel
    fps: float
    stereo_q: np.ndarray | None = None
    builder = None  # a stereo source's StereoFrameBuilder: it delivers raw pairs, built when they are processed

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.started = threading.Event()  # set when the source begins to deliver (after :meth:`_prepare`)
        self.error: Exception | None = None
        self.captured = 0
        self.missed = 0  # frames the camera numbered that never reached us (lost in its driver's queue)
        self._slot: LatestSlot | None = None
        self._tap: Tap | None = None

    def start(self, slot: LatestSlot, tap: Tap | None = None) -> None:
        self._slot, self._tap = slot, tap
        self._thread = threading.Thread(target=self._guarded, name=f"twistcap-{self.kind}", daemon=True)
        self._thread.start()

    def _guarded(self) -> None:
        try:
            self._prepare()
            if self._stop.is_set():
                return
            self.started.set()
            self._run()
        except Exception as exc:  # reported by the capture loop once it has saved what it has
            self.error = exc
        finally:
            self._slot.close()

    def _deliver(self, frame: Frame, raw: tuple = ()) -> None:
        self._put(Captured(frame, time.monotonic(), raw))

    def _deliver_pair(self, index: int, time_s: float, left: np.ndarray, right: np.ndarray) -> None:
        """A stereo source's raw views, rectified and matched only if the pipeline takes them."""
        self._put(Captured(None, time.monotonic(), (left, right), index, time_s))

    def _put(self, item: Captured) -> None:
        self.captured += 1
        if self._tap is not None:
            self._tap(item)
        self._slot.put(item)

    def _prepare(self) -> None:
        """Work in the capture thread before the first frame (a replay decodes its frames ahead)."""

    def _run(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def describe(self) -> dict:
        return {"source": self.kind, "width": self.camera.width, "height": self.camera.height, "fps": self.fps}


class ReplaySource(Source):
    """A recording delivered at its own frame rate on a clock, as a camera would: when processing falls
    behind, frames are dropped, not queued. Frames keep the recording's frame numbers and times.

    ``preload``: decode every frame into memory before the clock starts, as a camera hands its frames over
    decoded; otherwise they are decoded while they play, and that decoding (about 15 ms of CPU per 640x480
    RGB-D frame) takes its share of the cores the pipeline runs on. Default: for recordings whose frames fit
    in :data:`PRELOAD_MAX_BYTES`. A stereo recording plays its raw views, as a stereo camera delivers them:
    their rectifying and matching is the host's work, done for the frames the pipeline takes.
    """

    kind = "replay"

    def __init__(self, recording, *, speed: float = 1.0, preload: bool | None = None) -> None:
        super().__init__()
        if not speed > 0:
            raise InputError(f"replay speed must be positive, got {speed}")
        self.recording = recording
        self.camera, self.fps, self.stereo_q = recording.camera, recording.fps, recording.stereo_q
        self.builder = getattr(recording, "builder", None) if self.stereo_q is not None else None
        self.speed = speed
        if preload is None:
            preload = len(recording) * _frame_bytes(self.camera, self.builder) <= PRELOAD_MAX_BYTES
        self.preload = preload
        self.late = 0  # frames decoded after their due time (the source itself could not keep up)
        self._decoded = None
        self._frames: list[Frame] | None = None
        self._pairs: list | None = None  # a stereo replay's raw views, when preloaded
        self._t0: float | None = None  # the clock: time.monotonic() when the recording's time 0 was due

    def start(self, slot: LatestSlot, tap: Tap | None = None) -> None:
        from ..io.prefetch import DecodedFrames

        # Decoded ahead, in processes of their own where they can start: forked here, before the replay's
        # thread, so that decoding does not contend with the pipeline for the interpreter lock.
        if self.builder is None:
            self._decoded = DecodedFrames(self.recording, behind_pipeline=False)
        super().start(slot, tap)

    def _prepare(self) -> None:
        if self.builder is not None:
            if self.preload:  # two threads: the PNG decoders release the interpreter lock
                with ThreadPoolExecutor(2) as pool:
                    self._pairs = list(pool.map(self._read_pair, range(len(self.recording))))
            return
        if not self.preload:
            return
        frames = []
        try:
            with contextlib.closing(iter(self._decoded)) as decoded:
                for frame in decoded:
                    if self._stop.is_set():
                        break
                    frames.append(frame)
        finally:
            self._decoded.close()  # the decoders' processes end before the clock starts (or at an error)
        self._frames = frames

    def _read_pair(self, position: int) -> tuple[np.ndarray, np.ndarray] | None:
        return None if self._stop.is_set() else self.recording.read_pair(position)

    def _due(self, time_s: float) -> bool:
        """Wait until the frame at ``time_s`` (the recording's clock) is due; False if stopped meanwhile."""
        if self._t0 is None:
            self._t0 = time.monotonic() - time_s / self.speed
        wait = self._t0 + time_s / self.speed - time.monotonic()
        if wait > 0:
            return not self._stop.wait(wait)
        self.late += wait < -0.5 / self.fps
        return not self._stop.is_set()

    def _run(self) -> None:
        self._t0 = None
        if self.builder is not None:
            return self._run_pairs()
        frames = iter(self._frames if self._frames is not None else self._decoded)
        try:
            for frame in frames:
                if self._stop.is_set() or not self._due(frame.time_s):
                    return
                self._deliver(frame)
        finally:
            if self._frames is None:
                frames.close()  # stops a reader thread
            self._frames = None
            self._decoded.close()  # and decoder processes, also when no frame was read

    def _run_pairs(self) -> None:
        rec = self.recording
        try:
            for position in range(len(rec)):
                pair = self._pairs[position] if self._pairs is not None else rec.read_pair(position)
                time_s = float(rec.timestamps[position] - rec.timestamps[0])
                if pair is None or not self._due(time_s):
                    return
                self._deliver_pair(int(rec.frame_numbers[position]), time_s, *pair)
        finally:
            self._pairs = None

    def describe(self) -> dict:
        return {**super().describe(), "recording": str(self.recording.path), "layout": self.recording.kind,
                "speed": self.speed, "preloaded": self.preload, "frames_late": self.late}


PRELOAD_MAX_BYTES = 2 * 2**30  # a replay's frames decoded into memory at most (about 450 RGB-D frames of 640x480)


def _frame_bytes(camera: CameraModel, builder=None) -> int:
    """A decoded frame in memory: an RGB-D frame as a decoder's shared-memory slot holds it, or the two raw
    views of a stereo pair."""
    from .._fork import FrameLayout

    if builder is not None:
        w, h = builder.image_size
        return 2 * w * h * 3
    return FrameLayout(camera.height, camera.width, stereo=False).slot_bytes


class OpenCVSource(Source):
    """Stereo from OpenCV cameras: two devices (``opencv:0,1``), or one that delivers both views side by side
    in one image. Video files stand in for devices (paced at their own frame rate)."""

    kind = "opencv"

    def __init__(self, devices: list[str], calibration: str | Path, *, side_by_side: bool = False,
                 stereo_config=None) -> None:
        import cv2

        from ..calib.stereo import read_stereo_yaml
        from ..io.stereo import StereoFrameBuilder

        super().__init__()
        if side_by_side != (len(devices) == 1):
            raise InputError("opencv: give two cameras (opencv:0,1), or one with --side-by-side")
        self.builder = StereoFrameBuilder(read_stereo_yaml(calibration), stereo_config)
        self.camera, self.stereo_q = self.builder.camera, self.builder.q
        self.devices, self.side_by_side = devices, side_by_side
        self.captures = []
        for d in devices:
            cap = cv2.VideoCapture(int(d) if d.isdigit() else d)
            if not cap.isOpened():
                raise InputError(f"opencv:{d}: cannot open the camera or video file")
            self.captures.append(cap)
        self.files = all(not d.isdigit() for d in devices)
        fps = self.captures[0].get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and fps > 0 else 30.0
        w, h = self.builder.image_size
        got_w = int(self.captures[0].get(cv2.CAP_PROP_FRAME_WIDTH)) // (2 if side_by_side else 1)
        got_h = int(self.captures[0].get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (got_w, got_h) != (w, h):
            raise InputError(f"opencv:{','.join(devices)}: the cameras deliver {got_w}x{got_h} per view, the stereo "
                             f"calibration is for {w}x{h}")

    def _read(self) -> tuple[np.ndarray, np.ndarray] | None:
        import cv2

        for cap in self.captures:  # grab both first, then decode: the two exposures as close as possible
            if not cap.grab():
                return None
        images = []
        for cap in self.captures:
            ok, bgr = cap.retrieve()
            if not ok:
                return None
            images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        if self.side_by_side:
            half = images[0].shape[1] // 2
            return np.ascontiguousarray(images[0][:, :half]), np.ascontiguousarray(images[0][:, half:])
        return images[0], images[1]

    def _run(self) -> None:
        t0 = time.monotonic()
        n = 0
        source = f"opencv:{','.join(self.devices)}"
        while not self._stop.is_set():
            pair = self._read()
            if pair is None:
                if self.files:
                    return  # end of the video files
                raise InputError(f"{source}: the camera stopped delivering frames")
            if self.files:  # a file is read as fast as it decodes: deliver it at its frame rate instead
                wait = t0 + n / self.fps - time.monotonic()
                if wait > 0 and self._stop.wait(wait):
                    return
            time_s = n / self.fps if self.files else time.monotonic() - t0
            self._deliver_pair(n, time_s, *pair)
            n += 1

    def stop(self) -> None:
        super().stop()
        for cap in self.captures:
            cap.release()

    def describe(self) -> dict:
        return {**super().describe(), "devices": self.devices, "side_by_side": self.side_by_side,
                "baseline_m": round(self.builder.rectifier.calib.baseline_m, 4)}


class RealSenseSource(Source):
    """An Intel RealSense (or a ``pyrealsense2.software_device`` standing in for one): colour and depth at the
    chosen size and fps, depth aligned to colour, intrinsics and depth scale from the device. With ``record``,
    ``rs.recorder`` writes what the device delivers (its own file format; ``run`` reads it back)."""

    kind = "realsense"

    def __init__(self, serial: str | None = None, *, width: int | None = 640, height: int | None = 480,
                 fps: int | None = 30, device=None, record: str | Path | None = None) -> None:
        from ..io.realsense import RsStreams, import_rs, open_device

        super().__init__()
        rs = import_rs()
        self.device = device if device is not None else open_device(serial)
        self.recorder = None
        if record is not None:
            record = Path(record)
            if record.suffix not in (".bag", ".db3"):
                raise InputError(f"{record}: a RealSense recording is a .bag or .db3 file")
            self.record_path = record
            self._record_tmp = record.with_name(record.stem + ".part" + record.suffix)
            self.recorder = rs.recorder(str(self._record_tmp), self.device)
        self.streams = RsStreams(self.device, width=width, height=height, fps=fps)
        self.camera, self.fps = self.streams.camera, self.streams.fps
        self.serial = self.streams.serial()

    def _run(self) -> None:
        from ..calib.camera import depth_to_points

        self.streams.start()
        t0 = last = None
        while not self._stop.is_set():
            pair = self.streams.next_pair(timeout_s=0.2)
            if pair is None:
                continue
            if t0 is None:
                t0 = pair.timestamp_ms
            elif pair.number > last + 1:  # the driver's queue overflowed, or a frame lost its depth
                self.missed += pair.number - last - 1
            last = pair.number
            self._deliver(Frame(pair.number, (pair.timestamp_ms - t0) / 1000.0, pair.color,
                                depth_to_points(pair.depth, self.camera)))

    def stop(self) -> None:
        super().stop()
        self.streams.stop()
        if self.recorder is not None:
            import os

            self.recorder.pause()
            self.recorder = None  # the file is closed when the recorder is released
            import gc

            gc.collect()
            if self._record_tmp.exists():
                os.replace(self._record_tmp, self.record_path)

    def describe(self) -> dict:
        return {**super().describe(), "serial": self.serial}


def open_source(spec: str, *, stereo_calib: str | Path | None = None, side_by_side: bool = False,
                width: int = 640, height: int = 480, fps: int = 30, record: str | Path | None = None,
                stereo_config=None, speed: float = 1.0, preload: bool | None = None) -> Source:
    """A source from its command-line form: ``realsense[:SERIAL]``, ``opencv:I[,J]`` or ``replay:PATH``."""
    kind, _, rest = spec.partition(":")
    if kind == "realsense":
        return RealSenseSource(rest or None, width=width, height=height, fps=fps, record=record)
    if kind == "opencv":
        if stereo_calib is None:
            raise InputError("opencv: a stereo camera needs its calibration (--stereo-calib stereo.yaml from "
                             "'twistcap calibrate-stereo')")
        devices = [d.strip() for d in rest.split(",") if d.strip()]
        if not devices:
            raise InputError("opencv: name the camera(s), e.g. opencv:0,1")
        return OpenCVSource(devices, stereo_calib, side_by_side=side_by_side, stereo_config=stereo_config)
    if kind == "replay":
        from ..io.open import open_recording

        if not rest:
            raise InputError("replay: name the recording, e.g. replay:rec/")
        return ReplaySource(open_recording(rest, stereo=stereo_config), speed=speed, preload=preload)
    raise InputError(f"{spec}: unknown source (realsense[:SERIAL], opencv:I,J or replay:PATH)")
