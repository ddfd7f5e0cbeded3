"""TUM RGB-D benchmark layout (rgb.txt, depth.txt, rgb/, depth/, optional groundtruth.txt).

Colour and depth are associated by nearest timestamp (within ``max_dt_s``, each depth used once);
depth PNGs are uint16 with metres = value / 5000. Intrinsics come from ``camera.json`` in the folder
or from a named preset.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ..calib.camera import depth_to_points
from ..errors import InputError
from ..types import CameraModel
from .images import read_color, read_depth
from .recording import Recording, camera_from_dict, read_json

TUM_DEPTH_SCALE = 5000.0

#: Published intrinsics of the TUM RGB-D sequences (colour camera; depth is registered to it).
TUM_PRESETS: dict[str, CameraModel] = {
    "tum-fr1": CameraModel(640, 480, 517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
                           TUM_DEPTH_SCALE),
    "tum-fr2": CameraModel(640, 480, 520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
                           TUM_DEPTH_SCALE),
    "tum-fr3": CameraModel(640, 480, 535.4, 539.2, 320.1, 247.6, (), TUM_DEPTH_SCALE),
}


def read_tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """Parse a TUM list file (``timestamp filename`` per line, ``#`` comments)."""
    if not path.exists():
        raise InputError(f"{path}: file not found")
    stamps: list[float] = []
    names: list[str] = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            stamp = float(parts[0])
        except ValueError:
            raise InputError(f"{path}:{lineno}: expected 'timestamp filename', got {line[:60]!r}") from None
        if len(parts) < 2:
            raise InputError(f"{path}:{lineno}: missing file name after timestamp")
        stamps.append(stamp)
        names.append(parts[1])
    if not stamps:
        raise InputError(f"{path}: no entries")
    return np.asarray(stamps), names


def associate(first: np.ndarray, second: np.ndarray, max_dt_s: float) -> list[tuple[int, int]]:
    """Pair timestamps one-to-one by nearest time, closest pairs first, within ``max_dt_s``.

    Parameters
    ----------
    first, second : (N,), (M,) float
        Timestamps in seconds.

    Returns
    -------
    list of (i, j)
        Index pairs sorted by ``i``.

    >>> associate(np.array([0.0, 0.033, 0.066]), np.array([0.001, 0.07, 0.5]), 0.02)
    [(0, 0), (2, 1)]
    """
    order = np.argsort(second)
    sorted_second = second[order]
    candidates: list[tuple[float, int, int]] = []
    for i, t in enumerate(first):
        k = int(np.searchsorted(sorted_second, t))
        for kk in (k - 1, k, k + 1):
            if 0 <= kk < len(sorted_second):
                dt = abs(sorted_second[kk] - t)
                if dt <= max_dt_s:
                    candidates.append((dt, i, int(order[kk])))
    candidates.sort()
    used_first: set[int] = set()
    used_second: set[int] = set()
    pairs = []
    for dt, i, j in candidates:
        if i in used_first or j in used_second:
            continue
        used_first.add(i)
        used_second.add(j)
        pairs.append((i, j))
    return sorted(pairs)


def preset_for(path: Path) -> str | None:
    """Guess the preset from a folder name like ``rgbd_dataset_freiburg2_desk``."""
    match = re.search(r"freiburg([123])", str(path.resolve()))
    return f"tum-fr{match.group(1)}" if match else None


class TumRecording(Recording):
    kind = "tum"

    def __init__(self, path: str | os.PathLike, *, camera_preset: str | None = None, max_dt_s: float = 0.02) -> None:
        path = Path(path)
        camera_file = path / "camera.json"
        if camera_preset is not None:
            if camera_preset not in TUM_PRESETS:
                raise InputError(f"camera preset {camera_preset!r} is unknown "
                                 f"(choose from {', '.join(TUM_PRESETS)})")
            camera = TUM_PRESETS[camera_preset]
            self.camera_source = camera_preset
        elif camera_file.exists():
            camera, _ = camera_from_dict(read_json(camera_file, "camera.json"), camera_file,
                                         defaults={"depth_scale": TUM_DEPTH_SCALE}, extra_keys=("fps",))
            self.camera_source = str(camera_file)
        else:
            guess = preset_for(path)
            if guess is None:
                raise InputError(f"{path}: TUM recording without camera.json; give the camera preset "
                                 f"(tum-fr1, tum-fr2 or tum-fr3)")
            camera = TUM_PRESETS[guess]
            self.camera_source = f"{guess} (from the folder name)"
        rgb_t, rgb_names = read_tum_list(path / "rgb.txt")
        depth_t, depth_names = read_tum_list(path / "depth.txt")
        pairs = associate(rgb_t, depth_t, max_dt_s)
        if not pairs:
            raise InputError(f"{path}: no colour frame has a depth frame within {max_dt_s * 1000:.0f} ms")
        self._colors = [path / rgb_names[i] for i, _ in pairs]
        self._depths = [path / depth_names[j] for _, j in pairs]
        self.unmatched = len(rgb_t) - len(pairs)
        stamps = rgb_t[[i for i, _ in pairs]]
        fps = 1.0 / float(np.median(np.diff(stamps))) if len(stamps) > 1 else 30.0
        self.groundtruth = self._read_groundtruth(path / "groundtruth.txt")
        super().__init__(path, camera, fps, np.arange(len(pairs)), stamps)

    @staticmethod
    def _read_groundtruth(path: Path) -> np.ndarray | None:
        """(K, 8) rows ``timestamp tx ty tz qx qy qz qw`` or None when absent."""
        if not path.exists():
            return None
        rows = []
        for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            try:
                values = [float(x) for x in line.split()]
            except ValueError:
                raise InputError(f"{path}:{lineno}: expected 8 numbers") from None
            if len(values) != 8:
                raise InputError(f"{path}:{lineno}: expected 8 numbers, got {len(values)}")
            rows.append(values)
        return np.asarray(rows).reshape(-1, 8)

    def describe(self) -> dict:
        info = super().describe()
        info["camera"] = self.camera_source
        info["unmatched_colour_frames"] = self.unmatched
        if self.groundtruth is not None:
            info["groundtruth_poses"] = len(self.groundtruth)
        return info

    def _load(self, position: int) -> tuple[np.ndarray, np.ndarray]:
        color_file, depth_file = self._colors[position], self._depths[position]
        color = read_color(color_file)
        depth = read_depth(depth_file)
        if color.shape[:2] != (self.camera.height, self.camera.width):
            raise InputError(f"{color_file}: colour image is {color.shape[1]}x{color.shape[0]}, "
                             f"camera is {self.camera.width}x{self.camera.height}")
        if depth.shape != color.shape[:2]:
            raise InputError(f"{depth_file}: depth image is {depth.shape[1]}x{depth.shape[0]}, "
                             f"colour is {color.shape[1]}x{color.shape[0]}")
        return color, depth_to_points(depth, self.camera)
