"""The twistcap recording layout.

::

    camera.json      {"width", "height", "fx", "fy", "cx", "cy", "depth_scale", "fps", optional "distortion"}
    color/NNNNNN.png 8-bit colour (or .jpg)
    depth/NNNNNN.png 16-bit depth, metres = value / depth_scale, 0 = invalid
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable

import numpy as np

from ..calib.camera import depth_to_points, points_to_depth
from ..errors import InputError
from ..types import CameraModel, Frame
from .atomic import atomic_directory
from .images import read_color, read_depth, write_png
from .numbered import check_gaps, list_numbered, match_numbered
from .recording import Recording, camera_from_dict, camera_to_dict, read_json


class TwistcapRecording(Recording):
    kind = "twistcap"

    def __init__(self, path: str | os.PathLike, *, strict: bool = False) -> None:
        path = Path(path)
        camera_file = path / "camera.json"
        camera, extras = camera_from_dict(read_json(camera_file, "camera.json"), camera_file, extra_keys=("fps",))
        fps = extras.get("fps")
        if fps is None:
            raise InputError(f"{camera_file}: missing field 'fps'")
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
            raise InputError(f"{camera_file}: field 'fps' must be a positive number, got {fps!r}")
        colors = list_numbered(path / "color", ("png", "jpg", "jpeg"))
        depths = list_numbered(path / "depth", ("png",))
        numbers = match_numbered(colors, depths, "colour", "depth")
        check_gaps(numbers, path / "color", strict=strict)
        self._colors = [colors[n] for n in numbers]
        self._depths = [depths[n] for n in numbers]
        numbers_arr = np.asarray(numbers)
        super().__init__(path, camera, float(fps), numbers_arr, numbers_arr / float(fps))

    def _load(self, position: int) -> tuple[np.ndarray, np.ndarray]:
        color_file, depth_file = self._colors[position], self._depths[position]
        color = read_color(color_file)
        depth = read_depth(depth_file)
        expected = (self.camera.height, self.camera.width)
        if color.shape[:2] != expected:
            raise InputError(f"{color_file}: colour image is {color.shape[1]}x{color.shape[0]}, "
                             f"camera.json says {self.camera.width}x{self.camera.height}")
        if depth.shape != expected:
            raise InputError(f"{depth_file}: depth image is {depth.shape[1]}x{depth.shape[0]}, "
                             f"colour is {color.shape[1]}x{color.shape[0]}")
        return color, depth_to_points(depth, self.camera)


class RecordingWriter:
    """Write a twistcap recording atomically: files go to a temporary folder renamed on success.

    >>> # with RecordingWriter(out, camera, fps=30) as writer:
    >>> #     writer.add(0, color, depth_u16)
    """

    def __init__(self, path: str | os.PathLike, camera: CameraModel, fps: float, *, overwrite: bool = False,
                 extra_camera_fields: dict | None = None) -> None:
        if not fps > 0:
            raise InputError(f"fps must be positive, got {fps}")
        self.path = Path(path)
        self.camera = camera
        self.fps = fps
        self._overwrite = overwrite
        self._extra = extra_camera_fields or {}
        self._ctx = None
        self.root: Path | None = None
        self.count = 0

    def __enter__(self) -> "RecordingWriter":
        self._ctx = atomic_directory(self.path, overwrite=self._overwrite)
        self.root = self._ctx.__enter__()
        (self.root / "color").mkdir()
        (self.root / "depth").mkdir()
        data = {**camera_to_dict(self.camera), "fps": self.fps, **self._extra}
        (self.root / "camera.json").write_text(json.dumps(data, indent=2) + "\n")
        return self

    def add(self, number: int, color: np.ndarray, depth: np.ndarray) -> None:
        """Add frame ``number``: colour (H, W, 3) uint8 RGB and depth (H, W) uint16 raw units."""
        assert self.root is not None, "use RecordingWriter as a context manager"
        if color.shape[:2] != (self.camera.height, self.camera.width) or depth.shape != color.shape[:2]:
            raise InputError(f"frame {number}: image size does not match the camera")
        if depth.dtype != np.uint16:
            raise InputError(f"frame {number}: depth must be uint16, got {depth.dtype}")
        write_png(self.root / "color" / f"{number:06d}.png", color, rgb=True)
        write_png(self.root / "depth" / f"{number:06d}.png", depth)
        self.count += 1

    def __exit__(self, *exc) -> bool:
        assert self._ctx is not None
        return bool(self._ctx.__exit__(*exc))


def write_recording(path: str | os.PathLike, camera: CameraModel, fps: float, frames: Iterable[Frame], *,
                    overwrite: bool = False) -> Path:
    """Write frames (with their point maps) in the twistcap layout. Returns the folder."""
    with RecordingWriter(path, camera, fps, overwrite=overwrite) as writer:
        for frame in frames:
            writer.add(frame.index, np.asarray(frame.color), points_to_depth(frame.points, camera))
    return Path(path)
