"""Full-frame baseline: threshold and label the whole image every frame, no prediction, no adaptation.

Identity comes from the largest blob (or, for markers sharing a colour, left-to-right order), as a
detector without memory must. Kept for speed and robustness comparisons with :class:`MarkerTracker`.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..config import SessionConfig
from ..types import CameraModel, Frame, MarkerObservation
from ._kernels import blob_position, component_pixels
from .hsv import range_bounds, range_center, threshold
from .tracker import colour_groups


class FullFrameDetector:
    def __init__(self, config: SessionConfig, camera: CameraModel) -> None:
        self.config = config
        self.camera = camera
        self.groups = colour_groups(config.marker)
        self.bounds = [range_bounds(*range_center(m.hsv_low, m.hsv_high)) for m in config.marker]

    def update(self, frame: Frame) -> list[MarkerObservation]:
        hsv = cv2.cvtColor(frame.color, cv2.COLOR_RGB2HSV)
        results: dict[int, MarkerObservation] = {}
        tc = self.config.tracker
        points = np.ascontiguousarray(frame.points)
        radius = self.config.marker_radius_m or 0.0
        for group in self.groups:
            mask = None
            for i in group:
                m = threshold(hsv, *self.bounds[i])
                mask = m if mask is None else cv2.bitwise_or(mask, m)
            n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
            areas = stats[1:, cv2.CC_STAT_AREA]
            order = np.argsort(-areas)[:len(group)] + 1
            order = [k for k in order if stats[k, cv2.CC_STAT_AREA] >= tc.min_px]
            order.sort(key=lambda k: centroids[k, 0])  # left to right = config order
            for i, k in zip(group, order):
                x, y, w, h = (int(a) for a in stats[k, :4])
                rows, cols = component_pixels(labels, k, x, y, w, h, 0, 0)
                pos = blob_position(points, rows, cols, radius, tc.depth_outlier_m, 3)
                name = self.config.marker[i].name
                if pos[2] == pos[2]:
                    results[i] = MarkerObservation(name, pos, centroids[k].copy(), int(stats[k, cv2.CC_STAT_AREA]),
                                                   "tracked")
        out = []
        for i, spec in enumerate(self.config.marker):
            out.append(results.get(i) or MarkerObservation(spec.name, np.full(3, np.nan), np.full(2, np.nan), 0,
                                                           "lost"))
        return out
