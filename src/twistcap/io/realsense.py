"""Intel RealSense through ``pyrealsense2`` (the optional extra ``twistcap[realsense]``): a live device, a
``software_device`` (how the tests stand in for a camera) and the files ``rs.recorder`` writes (``.bag`` /
``.db3``), all through one path: each sensor's frames in a queue of its own, colour and depth paired by
timestamp, depth aligned to the colour camera.

Pairing here rather than with ``rs.syncer``: the syncer pairs by arrival and, on playback and on software
devices, hands out depth of one frame with colour of the next.
"""

from __future__ import annotations

import os
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError
from ..types import CameraModel
from .recording import Recording

SUFFIXES = (".bag", ".db3")


def import_rs():
    """The ``pyrealsense2`` module, or one clear error line."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise InputError("RealSense needs pyrealsense2: pip install 'twistcap[realsense]' (on Linux it also needs "
                         "libusb-1.0)") from None
    return rs


def _camera(intr, depth_scale_m: float) -> CameraModel:
    coeffs = tuple(float(c) for c in intr.coeffs)
    return CameraModel(int(intr.width), int(intr.height), float(intr.fx), float(intr.fy), float(intr.ppx),
                       float(intr.ppy), coeffs if any(coeffs) else (), depth_scale=1.0 / depth_scale_m)


@dataclass(frozen=True)
class RsPair:
    """One colour frame with the depth frame taken at the same time, as arrays."""

    number: int  # the colour frame's number
    timestamp_ms: float
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) uint16 raw units, aligned to the colour camera


# librealsense#6887: under load a playback loses a frame now and then, and it was seen to lose the same frame
# twice in a row; counting the frames and reading one play the file up to this many times in all.
PLAYBACK_ATTEMPTS = 4


class RsStreams:
    """Colour and depth of one RealSense device (live, software or played back), opened sensor by sensor.

    Parameters
    ----------
    device
        A ``pyrealsense2`` device.
    width, height, fps
        The profile to open on a live device (None: the device's first colour and depth profiles).
    playback
        The device's playback interface, for a file: no frame may be lost, so the playback is paused while
        frames wait to be taken (a live device drops frames that wait, as a camera does).
    """

    def __init__(self, device, *, width: int | None = None, height: int | None = None, fps: int | None = None,
                 playback=None) -> None:
        rs = import_rs()
        self.rs = rs
        self.device = device
        self.sensors: list = []
        self.queues: dict[str, object] = {}
        profiles = {}
        for sensor in device.query_sensors():
            for profile in sensor.get_stream_profiles():
                kind = profile.stream_type()
                if kind not in (rs.stream.color, rs.stream.depth) or kind in profiles:
                    continue
                if not profile.is_video_stream_profile():
                    continue
                v = profile.as_video_stream_profile()
                if kind == rs.stream.color and profile.format() not in (rs.format.rgb8, rs.format.bgr8):
                    continue
                if kind == rs.stream.depth and profile.format() != rs.format.z16:
                    continue
                if (width and v.width() != width) or (height and v.height() != height) or \
                        (fps and profile.fps() != fps):
                    continue
                profiles[kind] = (sensor, v)
        missing = [name for kind, name in ((rs.stream.color, "colour"), (rs.stream.depth, "depth"))
                   if kind not in profiles]
        if missing:
            want = f" at {width}x{height} {fps} fps" if width else ""
            raise InputError(f"RealSense {self.serial()}: no {' and no '.join(missing)} stream{want}")
        self.color_profile, self.depth_profile = profiles[rs.stream.color][1], profiles[rs.stream.depth][1]
        depth_sensor = profiles[rs.stream.depth][0]
        self.depth_scale_m = float(depth_sensor.as_depth_sensor().get_depth_scale()) \
            if depth_sensor.is_depth_sensor() else float(depth_sensor.get_option(rs.option.depth_units))
        self.camera = _camera(self.color_profile.get_intrinsics(), self.depth_scale_m)
        self.depth_camera = _camera(self.depth_profile.get_intrinsics(), self.depth_scale_m)
        ex = self.depth_profile.get_extrinsics_to(self.color_profile)
        self.rotation = np.asarray(ex.rotation, dtype=np.float64).reshape(3, 3).T  # rs stores column-major
        self.translation = np.asarray(ex.translation, dtype=np.float64)
        self.fps = float(self.color_profile.fps())
        d, c = self.depth_camera, self.camera
        self.aligned = (d.width, d.height, d.fx, d.fy, d.cx, d.cy) == (c.width, c.height, c.fx, c.fy, c.cx, c.cy) \
            and np.allclose(self.rotation, np.eye(3)) and np.allclose(self.translation, 0.0)
        self.bgr = self.color_profile.format() == rs.format.bgr8
        self._profiles = profiles
        self.playback = playback
        self._paused = False
        # A file's end: its player says "stopped" when it has read the last message, which on a busy machine
        # can be well before the last frames reach the queues. Each stream's span of timestamps seen is
        # compared with the file's duration instead; a stream that ends early is waited for a few seconds.
        self._duration_ms = playback.get_duration().total_seconds() * 1000.0 if playback is not None else 0.0
        self._seen_ms: dict[str, list] = {}
        self._stopped_at: float | None = None
        self._pending: dict[str, list] = {"color": [], "depth": []}

    def serial(self) -> str:
        rs = self.rs
        try:
            return self.device.get_info(rs.camera_info.serial_number)
        except RuntimeError:
            return "?"

    def start(self) -> None:
        rs = self.rs
        for kind, name in ((rs.stream.depth, "depth"), (rs.stream.color, "color")):
            sensor, profile = self._profiles[kind]
            q = rs.frame_queue(256 if self.playback is not None else 4, True)
            sensor.open(profile)
            sensor.start(q)
            self.sensors.append(sensor)
            self.queues[name] = q

    def stop(self) -> None:
        for sensor in self.sensors:
            for call in (sensor.stop, sensor.close):
                try:
                    call()
                except RuntimeError:
                    pass
        self.sensors = []
        self.queues = {}  # let go of the frames still queued (they refer to their device)

    def _poll(self, name: str, timeout_ms: int) -> bool:
        ok, frame = self.queues[name].try_wait_for_frame(timeout_ms)
        if not ok:
            return False
        data = np.asanyarray(frame.get_data())
        stamp = frame.get_timestamp()
        self._pending[name].append((stamp, frame.get_frame_number(), data.copy()))
        self._seen_ms.setdefault(name, [stamp, stamp])[1] = stamp
        if self.playback is None:
            del self._pending[name][:-8]  # a live camera: frames that waited too long are stale
        elif not self._paused and len(self._pending[name]) > 32:
            self.playback.pause()
            self._paused = True
        return True

    def finished(self) -> bool:
        """A file played to its end, every frame taken."""
        if self.playback is None:
            return False
        if self._paused and min(len(v) for v in self._pending.values()) < 8:
            self.playback.resume()
            self._paused = False
        if self._paused or self.playback.current_status() != self.rs.playback_status.stopped:
            return False
        if self.reached_end:
            return True
        if self._stopped_at is None:
            self._stopped_at = time.monotonic()
        return time.monotonic() - self._stopped_at > 3.0  # frames missing at the end of the file itself

    @property
    def reached_end(self) -> bool:
        """A file's playback: both streams have delivered frames up to the file's duration."""
        period_ms = 1000.0 / self.fps
        return len(self._seen_ms) == 2 and all(last - first >= self._duration_ms - 1.5 * period_ms
                                               for first, last in self._seen_ms.values())

    def next_pair(self, timeout_s: float = 1.0) -> RsPair | None:
        """The next colour frame with its depth (within half a frame period), or None after ``timeout_s``
        without one."""
        deadline = time.monotonic() + timeout_s
        half_period = 500.0 / self.fps
        while time.monotonic() < deadline:
            for name in ("color", "depth"):
                while self._poll(name, 0):
                    pass
            pair = self._match(half_period)
            if pair is not None:
                return pair
            if self._paused:
                self.playback.resume()
                self._paused = False
            self._poll("color", 5) or self._poll("depth", 5)
        return None

    def _match(self, half_period: float) -> RsPair | None:
        colors, depths = self._pending["color"], self._pending["depth"]
        while colors and depths:
            tc, number, color = colors[0]
            best = min(range(len(depths)), key=lambda i: abs(depths[i][0] - tc))
            td, _, depth = depths[best]
            if abs(td - tc) <= half_period:
                del colors[0]
                del depths[: best + 1]
                return RsPair(int(number), float(tc), self._rgb(color), self.align(depth))
            if td > tc:  # this colour frame's depth was dropped by the device
                del colors[0]
            else:  # depth of a colour frame that will not come
                del depths[: best + 1]
        return None

    def _rgb(self, color: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(color[..., ::-1]) if self.bgr else color

    def align(self, depth: np.ndarray) -> np.ndarray:
        """Raw depth in the colour camera's pixels (what ``rs.align`` to colour gives)."""
        if self.aligned:
            return depth
        return align_depth(depth, self.depth_camera, self.camera, self.rotation, self.translation)


def align_depth(depth: np.ndarray, depth_camera: CameraModel, color_camera: CameraModel, rotation: np.ndarray,
                translation: np.ndarray) -> np.ndarray:
    """Raw depth (H, W) uint16 of ``depth_camera`` as seen from ``color_camera``: every depth pixel lifted to 3D,
    moved by ``rotation`` and ``translation`` (depth to colour), projected, the nearest kept where several land
    on one pixel; 0 where none does."""
    from ..calib.camera import depth_to_points, project

    d, c = depth_camera, color_camera
    points = depth_to_points(depth, d).reshape(-1, 3).astype(np.float64)
    points = points[np.isfinite(points[:, 2])]
    moved = points @ np.asarray(rotation).T + np.asarray(translation)
    moved = moved[moved[:, 2] > 0]
    uv = np.rint(project(moved, c)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
    units = np.full(c.width * c.height, np.inf)
    np.minimum.at(units, uv[ok, 1] * c.width + uv[ok, 0], moved[ok, 2] * c.depth_scale)
    units[~np.isfinite(units)] = 0
    return np.rint(units).astype(np.uint16).reshape(c.height, c.width)


def open_device(serial: str | None = None):
    """The connected RealSense with ``serial`` (the first one when None), or one clear error line."""
    rs = import_rs()
    devices = list(rs.context().query_devices())
    if not devices:
        raise InputError("realsense: no RealSense device connected")
    if serial is None:
        return devices[0]
    for d in devices:
        if d.get_info(rs.camera_info.serial_number) == serial:
            return d
    found = ", ".join(d.get_info(rs.camera_info.serial_number) for d in devices)
    raise InputError(f"realsense:{serial}: no device with that serial number (connected: {found})")


class RealSenseRecording(Recording):
    """A file written by ``rs.recorder`` (``.bag``, or ``.db3`` for the rosbag2 format), played back frame by
    frame (not in real time). Opening it plays it through once to count and time its frames."""

    kind = "realsense"
    decodes_in_processes = False  # librealsense plays back through threads of its own

    def __init__(self, path: str | os.PathLike) -> None:
        path = Path(path)
        self._rs = import_rs()
        frames: dict[int, float] = {}
        for attempt in range(PLAYBACK_ATTEMPTS):
            with self._player(path) as streams:
                camera, fps = streams.camera, streams.fps
                for pair in self._pairs(streams):
                    frames[pair.number] = pair.timestamp_ms / 1000.0
                complete = streams.reached_end
            numbers = sorted(frames)
            # librealsense's playback loses a frame now and then on a busy machine (librealsense#6887): where
            # the frame numbers have a gap or the end is missing, play the file again and keep what either saw.
            if not numbers or (complete and np.all(np.diff(numbers) == 1)):
                break
        stamps = [frames[n] for n in numbers]
        if not numbers:
            raise InputError(f"{path}: the RealSense file holds no colour frame with its depth")
        self._cursor: tuple | None = None
        # Close a playback left open when the interpreter exits: librealsense aborts the process otherwise.
        self._open_players: set = set()
        weakref.finalize(self, _stop_players, self._open_players)
        super().__init__(path, camera, fps, np.asarray(numbers), np.asarray(stamps))

    class _player:
        def __init__(self, path: Path) -> None:
            self.path = path

        def __enter__(self) -> RsStreams:
            rs = import_rs()
            try:
                device = rs.context().load_device(str(self.path))
            except RuntimeError as exc:
                raise InputError(f"{self.path}: not a RealSense recording ({exc})") from None
            playback = device.as_playback()
            playback.set_real_time(False)
            self.streams = RsStreams(device, playback=playback)
            self.streams.start()
            return self.streams

        def __exit__(self, *exc) -> None:
            self.streams.stop()

    @staticmethod
    def _pairs(streams: RsStreams) -> Iterator[RsPair]:
        # static: a generator bound to the recording, held in its cursor, would make a reference cycle, and a
        # dropped recording would close its playback only when (and where) the collector runs
        while True:
            pair = streams.next_pair(timeout_s=0.5)
            if pair is not None:
                yield pair
            elif streams.finished():
                return

    def _load(self, position: int) -> tuple:
        from ..calib.camera import depth_to_points

        wanted = int(self.frame_numbers[position])
        for attempt in range(PLAYBACK_ATTEMPTS):  # a playback on a busy machine may lose a frame: play again
            if self._cursor is None or self._cursor[0] >= wanted:  # (re)start; the cursor is at the last frame read
                self._close_cursor()
                player = self._player(self.path)
                self._cursor = (-1, player, self._pairs(player.__enter__()))
                self._open_players.add(player)
            _, player, pairs = self._cursor
            for pair in pairs:
                self._cursor = (pair.number, player, pairs)
                if pair.number == wanted:
                    return pair.color, depth_to_points(pair.depth, self.camera)
                if pair.number > wanted:
                    break
            self._close_cursor()
        raise InputError(f"{self.path}: frame {position} could not be read back")

    def _close_cursor(self) -> None:
        if self._cursor is not None:
            player = self._cursor[1]
            self._cursor = None
            self._open_players.discard(player)
            player.__exit__(None, None, None)


def _stop_players(players: set) -> None:
    for player in list(players):
        try:
            player.__exit__(None, None, None)
        except Exception:  # at exit, or after the device went away: nothing left to save
            pass
    players.clear()


class SoftwareCamera:
    """A ``pyrealsense2.software_device`` with a colour and a depth stream of ``camera``: frames pushed into it
    come out of its sensors as from a RealSense (how twistcap's live path is tested without one)."""

    def __init__(self, camera: CameraModel, fps: float = 30.0, serial: str = "TWISTCAP-SYNTH") -> None:
        rs = import_rs()
        self.rs, self.camera, self.fps = rs, camera, fps
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.serial_number, serial)
        self.device.register_info(rs.camera_info.name, "twistcap software camera")
        self._depth = self.device.add_sensor("Depth")
        self._color = self.device.add_sensor("Color")
        self._depth.add_read_only_option(rs.option.depth_units, 1.0 / camera.depth_scale)
        profiles = []
        for uid, (sensor, kind, fmt, bpp) in enumerate(((self._depth, rs.stream.depth, rs.format.z16, 2),
                                                         (self._color, rs.stream.color, rs.format.rgb8, 3))):
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid = kind, 0, uid
            vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = camera.width, camera.height, int(round(fps)), bpp, fmt
            intr = rs.intrinsics()
            intr.width, intr.height = camera.width, camera.height
            intr.fx, intr.fy, intr.ppx, intr.ppy = camera.fx, camera.fy, camera.cx, camera.cy
            intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
            vs.intrinsics = intr
            profiles.append(sensor.add_video_stream(vs))
        identity = rs.extrinsics()  # the two streams share one pinhole: depth is aligned to colour already
        identity.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        identity.translation = [0.0, 0.0, 0.0]
        profiles[0].register_extrinsics_to(profiles[1], identity)
        self._profiles = profiles

    def push(self, number: int, time_s: float, color: np.ndarray, depth: np.ndarray) -> None:
        """One frame: colour (H, W, 3) uint8 RGB and depth (H, W) uint16 raw units, at ``time_s`` seconds."""
        rs = self.rs
        for sensor, profile, pixels, bpp in ((self._depth, self._profiles[0], depth, 2),
                                             (self._color, self._profiles[1], color, 3)):
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(pixels)
            f.bpp, f.stride = bpp, self.camera.width * bpp
            f.timestamp = 1000.0 * time_s
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = int(number)
            f.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(f)
