"""The Recording interface: frames read lazily from disk, one at a time."""

from __future__ import annotations

import abc
import json
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..errors import InputError
from ..types import CameraModel, Frame


class Recording(abc.ABC):
    """A sequence of frames on disk. Frames are decoded only when asked for, so memory stays flat.

    Attributes
    ----------
    path : Path
    camera : CameraModel
        The camera the point maps are expressed in.
    fps : float
        Nominal frame rate (measured from timestamps where the layout has them).
    frame_numbers : (T,) int
        Number of each frame as stored (file number or position).
    timestamps : (T,) float
        Seconds as stored by the layout (absolute for TUM, index / fps for the twistcap layout).
    """

    kind: str = "?"

    def __init__(self, path: Path, camera: CameraModel, fps: float, frame_numbers: np.ndarray,
                 timestamps: np.ndarray) -> None:
        self.path = Path(path)
        self.camera = camera
        self.fps = float(fps)
        self.frame_numbers = np.asarray(frame_numbers, dtype=np.int64)
        self.timestamps = np.asarray(timestamps, dtype=np.float64)
        if len(self.frame_numbers) == 0:
            raise InputError(f"{self.path}: recording has no frames")

    def __len__(self) -> int:
        return len(self.frame_numbers)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.path} frames={len(self)} {self.camera.width}x{self.camera.height}>"

    #: Stereo recordings: the 4x4 disparity-to-depth matrix of the rectified pair (None otherwise).
    stereo_q: np.ndarray | None = None

    #: Whether a forked process may read this recording's frames (:mod:`~twistcap.io.decoder`); not where the
    #: reading goes through a library's own threads (librealsense's playback).
    decodes_in_processes: bool = True

    @abc.abstractmethod
    def _load(self, position: int) -> tuple:
        """(color (H, W, 3) uint8 RGB, points (H, W, 3) float32[, right (H, W, 3) uint8]) at ``position``."""

    def read(self, position: int) -> Frame:
        """The frame at ``position`` (0 .. len-1), decoded now."""
        if not 0 <= position < len(self):
            raise InputError(f"{self.path}: frame position {position} out of range 0..{len(self) - 1}")
        loaded = self._load(position)
        for array in loaded:
            array.setflags(write=False)
        return Frame(int(self.frame_numbers[position]), float(self.timestamps[position] - self.timestamps[0]),
                     *loaded)

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1) -> Iterator[Frame]:
        """Frames ``start`` .. ``stop - 1`` in order, one decoded at a time."""
        stop = len(self) if stop is None else min(stop, len(self))
        for position in range(start, stop, step):
            yield self.read(position)

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def describe(self) -> dict[str, Any]:
        """Static facts about the recording (no frame decoding)."""
        return {
            "path": str(self.path),
            "layout": self.kind,
            "frames": len(self),
            "width": self.camera.width,
            "height": self.camera.height,
            "fps": round(self.fps, 3),
            "first_timestamp": float(self.timestamps[0]),
            "last_timestamp": float(self.timestamps[-1]),
        }


def read_json(path: Path, what: str) -> dict[str, Any]:
    """Parse a JSON object file, turning every failure into an :class:`InputError` naming the file."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read {what} ({exc})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object")
    return data


def camera_from_dict(data: dict[str, Any], source: Path, *, defaults: dict[str, Any] | None = None,
                     extra_keys: tuple[str, ...] = ()) -> tuple[CameraModel, dict[str, Any]]:
    """Build a CameraModel from a camera.json object; returns it and the extra keys (e.g. fps).

    Every field problem is reported as ``<file>: field '<name>' ...``.
    """
    data = {**(defaults or {}), **data}
    allowed = {"width", "height", "fx", "fy", "cx", "cy", "depth_scale", "distortion", *extra_keys}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise InputError(f"{source}: unknown field(s) {', '.join(map(repr, unknown))} "
                         f"(allowed: {', '.join(sorted(allowed))})")
    values: dict[str, Any] = {}
    for name in ("width", "height"):
        values[name] = _field(data, name, source, int)
    for name in ("fx", "fy", "cx", "cy", "depth_scale"):
        values[name] = _field(data, name, source, float)
    dist = data.get("distortion", [])
    if not isinstance(dist, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in dist):
        raise InputError(f"{source}: field 'distortion' must be a list of numbers")
    values["distortion"] = tuple(float(x) for x in dist)
    try:
        camera = CameraModel(**values)
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None
    extras = {k: data[k] for k in extra_keys if k in data}
    return camera, extras


def _field(data: dict[str, Any], name: str, source: Path, kind: type) -> Any:
    if name not in data:
        raise InputError(f"{source}: missing field '{name}'")
    value = data[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{source}: field '{name}' must be a number, got {value!r}")
    if kind is int:
        if float(value) != int(value):
            raise InputError(f"{source}: field '{name}' must be an integer, got {value!r}")
        return int(value)
    return float(value)


def camera_to_dict(camera: CameraModel) -> dict[str, Any]:
    data: dict[str, Any] = {"width": camera.width, "height": camera.height, "fx": camera.fx, "fy": camera.fy,
                            "cx": camera.cx, "cy": camera.cy, "depth_scale": camera.depth_scale}
    if camera.distortion:
        data["distortion"] = list(camera.distortion)
    return data
