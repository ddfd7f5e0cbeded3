"""Composes the stages: frames in, session results out, one frame at a time.

``track`` runs the marker stage alone; ``run`` (markers, flow and twist) is the main job.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from . import __version__
from ._configload import to_dict
from ._timing import StageTimer
from .config import SessionConfig
from .io.atomic import atomic_file
from .io.recording import Recording
from .io.results import MarkerCsvWriter, write_session
from .types import Frame

Progress = Callable[[int, int], None]


def marker_quality(counts: dict[str, int], frames: int) -> dict:
    return {name: {"tracked_frames": n, "tracked_fraction": round(n / max(frames, 1), 4)} for name, n in counts.items()}


def track(recording: Recording, config: SessionConfig, out: str | Path, *, baseline: bool = False,
          progress: Progress | None = None) -> dict:
    """Track the markers of ``config`` through ``recording``; write ``out/markers.csv`` and ``out/session.json``.

    ``baseline`` uses the full-frame detector (no prediction) instead of the window tracker.
    """
    from .markers import FullFrameDetector, MarkerTracker

    out = Path(out)
    timer = StageTimer()
    detector = FullFrameDetector(config, recording.camera) if baseline else \
        MarkerTracker(config, recording.camera, stereo_q=recording.stereo_q)
    counts = {m.name: 0 for m in config.marker}
    n = 0
    decoded = DecodedFrames(recording, timer)
    with atomic_file(out / "markers.csv", newline="") as handle:
        writer = MarkerCsvWriter(handle)
        for frame in decoded:
            with timer.stage("markers"):
                observations = detector.update(frame)
            with timer.stage("write"):
                writer.write(frame.index, frame.time_s, observations)
            for o in observations:
                counts[o.name] += o.state == "tracked"
            n += 1
            if progress:
                progress(n, len(recording))
    session = _session(recording, config, "track-baseline" if baseline else "track", timer, n,
                       {"markers": marker_quality(counts, n)})
    session["timing"]["decode_seconds_in_reader_thread"] = round(decoded.reader_seconds, 4)
    write_session(out / "session.json", session)
    return session


def prefetch(frames: Iterator[Frame], depth: int = 3) -> Iterator[Frame]:
    """Decode ahead in a background thread (image decoding releases the GIL), so that decoding of frame t+1
    overlaps the processing of frame t on a second core. Errors are re-raised in the caller."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def worker() -> None:
        try:
            for frame in frames:
                while not stop.is_set():
                    try:
                        q.put(frame, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as exc:  # handed to the consumer
            q.put(exc)

    thread = threading.Thread(target=worker, name="twistcap-decode", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()


class DecodedFrames:
    """Frames of a recording decoded ahead in a reader thread (:func:`prefetch`). The main thread's waiting
    is booked in ``timer`` as ``decode_wait``; the decoding itself, on the other core, in ``reader_seconds``."""

    def __init__(self, recording: Recording, timer: StageTimer) -> None:
        self.recording = recording
        self.timer = timer
        self.reader_seconds = 0.0

    def _read(self) -> Iterator[Frame]:
        for position in range(len(self.recording)):
            t0 = time.perf_counter()
            frame = self.recording.read(position)
            self.reader_seconds += time.perf_counter() - t0
            yield frame

    def __iter__(self) -> Iterator[Frame]:
        frames = prefetch(self._read())
        while True:
            with self.timer.stage("decode_wait"):
                frame = next(frames, None)
            if frame is None:
                return
            yield frame


def flow_roi(config: SessionConfig, observations: dict, camera, margin_px: int = 24):
    """Pixel box covering every twist link's selection region (colour planes are converted only there)."""
    from .twist.select import region_bbox

    boxes = []
    for link in config.twist_links:
        a, b = observations.get(link.from_), observations.get(link.to)
        if a is not None and b is not None and a.tracked and b.tracked:
            box = region_bbox(np.asarray(a.position), np.asarray(b.position), camera, config.twist, margin_px)
            if box is not None:
                boxes.append(box)
    if not boxes:
        return (0, 0, 0, 0)
    return (min(b[0] for b in boxes), max(b[1] for b in boxes), min(b[2] for b in boxes), max(b[3] for b in boxes))


def run(recording: Recording, config: SessionConfig, out: str | Path, *, progress: Progress | None = None,
        keep_flows: bool = False) -> dict:
    """The main job: markers, invisible-marker flow and twist in one streaming pass.

    Writes ``out/markers.csv``, ``out/twist.csv``, ``out/palm.csv`` and ``out/session.json`` (formats in
    docs/formats.md). Returns the session dict.
    """
    from .flow import prepare_frame
    from .io.results import PalmCsvWriter, TwistCsvWriter
    from .markers import MarkerTracker
    from .twist import LinkTwist

    out = Path(out)
    timer = StageTimer()
    camera = recording.camera
    tracker = MarkerTracker(config, camera, stereo_q=recording.stereo_q)
    stereo = recording.stereo_q is not None
    links = [LinkTwist(link, config, camera, stereo=stereo) for link in config.twist_links]
    counts = {m.name: 0 for m in config.marker}
    link_stats = {link.name: {"estimated": 0, "flows": 0, "confidence": 0.0} for link in config.twist_links}
    decoded = DecodedFrames(recording, timer)
    n = 0
    with atomic_file(out / "markers.csv", newline="") as mh, atomic_file(out / "twist.csv", newline="") as th, \
            atomic_file(out / "palm.csv", newline="") as ph:
        markers_out, twist_out, palm_out = MarkerCsvWriter(mh), TwistCsvWriter(th), PalmCsvWriter(ph)
        for frame in decoded:
            with timer.stage("markers"):
                observations = tracker.update(frame)
            obs = {o.name: o for o in observations}
            with timer.stage("flow_prepare"):
                ff = prepare_frame(frame, camera, config.flow.hch, flow_roi(config, obs, camera), recording.stereo_q)
            with timer.stage("flow_and_twist"):
                estimates = [lt.update(ff, obs) for lt in links]
            with timer.stage("write"):
                markers_out.write(frame.index, frame.time_s, observations)
                for e in estimates:
                    twist_out.write(frame.index, frame.time_s, e.link, e.direction, e.rate_deg, e.twist_deg,
                                    e.n_flows, e.confidence)
                    palm_out.write(frame.index, frame.time_s, e.link, e.palm, e.palm_origin)
                    st = link_stats[e.link]
                    if np.isfinite(e.rate_deg):
                        st["estimated"] += 1
                        st["flows"] += e.n_flows
                        st["confidence"] += e.confidence
            for o in observations:
                counts[o.name] += o.state == "tracked"
            n += 1
            if progress:
                progress(n, len(recording))
        quality = {"markers": marker_quality(counts, n), "twist": {
            name: {"estimated_frames": st["estimated"], "estimated_fraction": round(st["estimated"] / max(n - 1, 1), 4),
                   "mean_flows": round(st["flows"] / max(st["estimated"], 1), 1),
                   "mean_confidence": round(st["confidence"] / max(st["estimated"], 1), 3)}
            for name, st in link_stats.items()}}
        session = _session(recording, config, "run", timer, n, quality)
        session["timing"]["decode_seconds_in_reader_thread"] = round(decoded.reader_seconds, 4)
        session["twist_method"] = config.twist.method
        session["twist_for_sensor"] = {"sensor": "stereo" if stereo else "rgbd",
                                       "fit_space": links[0].config.fit_space if links else None,
                                       "frame_gap": links[0].config.frame_gap if links else None,
                                       "keyframe_max_deg": links[0].config.keyframe_max_deg if links else None,
                                       "limb_filter": links[0].config.limb_filter if links else None,
                                       "lk_mask": config.flow.lk_mask_for(stereo)}
        write_session(out / "session.json", session)
    return session


def _session(recording: Recording, config: SessionConfig, command: str, timer: StageTimer, frames: int,
             quality: dict) -> dict:
    return {"twistcap_version": __version__, "command": command, "recording": recording.describe(),
            "frames_processed": frames, "config": to_dict(config), "timing": timer.report(frames),
            "quality": quality}

