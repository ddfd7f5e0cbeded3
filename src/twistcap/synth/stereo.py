"""Stereo mode of the renderer: the same scene seen from a second camera ``baseline_m`` to the right."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..calib.stereo import StereoCalibration, write_stereo_yaml
from ..io.atomic import atomic_directory
from ..io.images import write_png
from .render import render
from .sensor import noisy_color


class StereoRecordingWriter:
    """left/, right/, stereo.yaml (ideal pinhole pair: K1 = K2, no distortion, R = I, T = (-B, 0, 0)),
    camera.json with the fps."""

    def __init__(self, path, camera, fps: float, *, overwrite: bool = False, config=None) -> None:
        self.path = Path(path)
        self.camera = camera
        self.fps = fps
        self.config = config
        self._overwrite = overwrite
        self.baseline = config.baseline_m
        self.right_from_left = np.eye(4)
        self.right_from_left[0, 3] = -self.baseline  # X_right = X_left + T, T = (-B, 0, 0)
        self._background = None

    def __enter__(self):
        self._ctx = atomic_directory(self.path, overwrite=self._overwrite)
        self.root = self._ctx.__enter__()
        (self.root / "left").mkdir()
        (self.root / "right").mkdir()
        K = self.camera.matrix
        calib = StereoCalibration(K, np.zeros(5), K.copy(), np.zeros(5), np.eye(3),
                                  self.right_from_left[:3, 3:].copy(), (self.camera.width, self.camera.height))
        write_stereo_yaml(self.root / "stereo.yaml", calib.rectified())
        (self.root / "camera.json").write_text(json.dumps({"fps": self.fps}) + "\n")
        return self

    def add_stereo(self, number: int, left_color: np.ndarray, scene, rays, gain: float, rng) -> None:
        if self._background is None and scene.static_lighting:
            self._background = scene.background(self.right_from_left)
        prims, _ = scene.primitives(number, self.right_from_left)
        right = render(prims, self.camera, rays, self._background, scene.lighting(number))
        right_color = noisy_color(right.color, gain, self.config.sensor, rng)
        write_png(self.root / "left" / f"{number:06d}.png", left_color, rgb=True)
        write_png(self.root / "right" / f"{number:06d}.png", right_color, rgb=True)

    def __exit__(self, *exc):
        return bool(self._ctx.__exit__(*exc))
