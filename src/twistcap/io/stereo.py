"""Stereo recordings: ``left/NNNNNN.png``, ``right/NNNNNN.png``, ``stereo.yaml`` and optional ``camera.json``
(``{"fps": ...}``). Frames are rectified, matched by semi-global block matching and lifted to 3D in the
rectified left camera; their colour is the rectified left image."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import cv2
import numpy as np

from ..calib.disparity import Rectifier, disparity, disparity_to_points, make_matcher
from ..calib.stereo import read_stereo_yaml
from ..errors import InputError
from .images import read_color
from .numbered import check_gaps, list_numbered, match_numbered
from .recording import Recording, read_json


class StereoFrameBuilder:
    """A raw stereo pair -> (rectified left, point map, rectified right): what a stereo recording and a live
    stereo camera share."""

    def __init__(self, calib, config=None) -> None:
        from ..config import StereoConfig

        self.config = config or StereoConfig()
        self.rectifier = Rectifier.from_calibration(calib, alpha=self.config.alpha)
        self._local = threading.local()  # one matcher per thread: frames may be built by several readers
        self.camera = self.rectifier.camera
        self.q = self.rectifier.calib.Q

    @property
    def matcher(self):
        if not hasattr(self._local, "matcher"):
            self._local.matcher = make_matcher(self.config)
        return self._local.matcher

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) the calibration was made at."""
        return self.rectifier.calib.image_size

    def build(self, left: np.ndarray, right: np.ndarray, source: str = "stereo pair") -> tuple:
        w, h = self.image_size
        for side, img in (("left", left), ("right", right)):
            if img.shape[:2] != (h, w):
                raise InputError(f"{source}: {side} image is {img.shape[1]}x{img.shape[0]}, the stereo calibration "
                                 f"is for {w}x{h}")
        left_r, right_r = self.rectifier.rectify(left, right)
        gl = cv2.cvtColor(left_r, cv2.COLOR_RGB2GRAY)
        gr = cv2.cvtColor(right_r, cv2.COLOR_RGB2GRAY)
        points = disparity_to_points(disparity(self.matcher, gl, gr), self.q)
        return np.ascontiguousarray(left_r), points, np.ascontiguousarray(right_r)


class StereoRecording(Recording):
    kind = "stereo"

    def __init__(self, path: str | os.PathLike, *, config=None, strict: bool = False) -> None:
        from ..config import StereoConfig

        path = Path(path)
        self.config = config or StereoConfig()
        self.builder = StereoFrameBuilder(read_stereo_yaml(path / "stereo.yaml"), self.config)
        self.rectifier = self.builder.rectifier
        fps = 30.0
        if (path / "camera.json").exists():
            data = read_json(path / "camera.json", "camera.json")
            unknown = sorted(set(data) - {"fps"})
            if unknown:
                raise InputError(f"{path / 'camera.json'}: a stereo recording's camera.json holds only 'fps', "
                                 f"got {', '.join(unknown)}")
            fps = data.get("fps", fps)
            if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
                raise InputError(f"{path / 'camera.json'}: field 'fps' must be a positive number")
        lefts = list_numbered(path / "left", ("png", "jpg", "jpeg"))
        rights = list_numbered(path / "right", ("png", "jpg", "jpeg"))
        numbers = match_numbered(lefts, rights, "left", "right")
        check_gaps(numbers, path / "left", strict=strict)
        self._lefts = [lefts[n] for n in numbers]
        self._rights = [rights[n] for n in numbers]
        n = np.asarray(numbers)
        super().__init__(path, self.rectifier.camera, float(fps), n, n / float(fps))
        self.stereo_q = self.rectifier.calib.Q

    def describe(self) -> dict:
        info = super().describe()
        info["baseline_m"] = round(self.rectifier.calib.baseline_m, 4)
        return info

    def read_pair(self, position: int) -> tuple[np.ndarray, np.ndarray]:
        """The raw (unrectified) left and right views of one frame, as a stereo camera delivers them."""
        fl, fr = self._lefts[position], self._rights[position]
        left, right = read_color(fl), read_color(fr)
        w, h = self.builder.image_size
        for f, img in ((fl, left), (fr, right)):
            if img.shape[:2] != (h, w):
                raise InputError(f"{f}: image is {img.shape[1]}x{img.shape[0]}, stereo.yaml says {w}x{h}")
        return left, right

    def _load(self, position: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.builder.build(*self.read_pair(position), str(self._lefts[position]))
