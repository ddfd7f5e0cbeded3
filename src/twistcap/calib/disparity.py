"""Rectification maps and disparity -> point maps for a calibrated stereo pair."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..types import CameraModel
from .stereo import StereoCalibration

_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh": cv2.STEREO_SGBM_MODE_HH, "hh4": cv2.STEREO_SGBM_MODE_HH4}


@dataclass(eq=False)
class Rectifier:
    """Precomputed rectification maps of both cameras, and the rectified left camera."""

    calib: StereoCalibration
    map_left: tuple[np.ndarray, np.ndarray]
    map_right: tuple[np.ndarray, np.ndarray]
    camera: CameraModel  # rectified left camera (no distortion)

    @classmethod
    def from_calibration(cls, calib: StereoCalibration, *, alpha: float = 0.0) -> "Rectifier":
        c = calib if calib.R1 is not None else calib.rectified(alpha)
        size = c.image_size
        ml = cv2.initUndistortRectifyMap(c.K1, c.D1, c.R1, c.P1, size, cv2.CV_16SC2)
        mr = cv2.initUndistortRectifyMap(c.K2, c.D2, c.R2, c.P2, size, cv2.CV_16SC2)
        P = c.P1
        camera = CameraModel(size[0], size[1], float(P[0, 0]), float(P[1, 1]), float(P[0, 2]), float(P[1, 2]))
        return cls(c, ml, mr, camera)

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (cv2.remap(left, *self.map_left, cv2.INTER_LINEAR),
                cv2.remap(right, *self.map_right, cv2.INTER_LINEAR))


def make_matcher(config, channels: int = 1):
    """cv2.StereoSGBM configured from a :class:`twistcap.config.StereoConfig`."""
    b = config.block_size
    return cv2.StereoSGBM_create(minDisparity=config.min_disparity, numDisparities=config.num_disparities,
                                 blockSize=b, P1=config.p1_factor * channels * b * b,
                                 P2=config.p2_factor * channels * b * b, disp12MaxDiff=config.disp12_max_diff,
                                 uniquenessRatio=config.uniqueness_ratio,
                                 speckleWindowSize=config.speckle_window_size, speckleRange=config.speckle_range,
                                 preFilterCap=config.pre_filter_cap, mode=_MODES[config.mode])


def disparity(matcher, left_gray: np.ndarray, right_gray: np.ndarray) -> np.ndarray:
    """(H, W) float32 disparity in pixels of the left image, NaN where invalid (no match, failed
    left-right check, removed speckle)."""
    d = matcher.compute(left_gray, right_gray).astype(np.float32) / 16.0
    d[d < matcher.getMinDisparity()] = np.nan
    return d


def disparity_to_points(disp: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 points of the rectified left camera from disparity (NaN where invalid)."""
    pts = cv2.reprojectImageTo3D(np.nan_to_num(disp, nan=-1.0), Q, handleMissingValues=False)
    pts = pts.astype(np.float32, copy=False)
    bad = ~(disp > 0) | ~np.isfinite(pts[..., 2]) | (pts[..., 2] <= 0)
    pts[bad] = np.nan
    return pts
