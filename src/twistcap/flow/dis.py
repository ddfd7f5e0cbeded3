"""The comparison baseline for the invisible markers' flow: OpenCV's dense DIS optical flow lifted to 3D."""

from __future__ import annotations

import cv2
import numpy as np

from ..types import Flow3D


def dis_flow(frame_a, frame_b, pixels: np.ndarray, *, preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM) -> Flow3D:
    """Baseline: dense optical flow (OpenCV DIS) lifted to 3D with both frames' raw points (bilinear at the
    end point; invalid when any of the four neighbours has no depth)."""
    ga = cv2.cvtColor(np.ascontiguousarray(frame_a.color), cv2.COLOR_RGB2GRAY)
    gb = cv2.cvtColor(np.ascontiguousarray(frame_b.color), cv2.COLOR_RGB2GRAY)
    dis = cv2.DISOpticalFlow_create(preset)
    flow = dis.calc(ga, gb, None)
    pixels = np.asarray(pixels).astype(np.int64)
    u, v = pixels[:, 0], pixels[:, 1]
    start = frame_a.points[v, u].astype(np.float64)
    end_uv = pixels + flow[v, u].astype(np.float64)
    end = bilinear_points(frame_b.points, end_uv)
    valid = np.isfinite(start).all(axis=1) & np.isfinite(end).all(axis=1)
    return Flow3D(start, end, np.zeros(len(pixels)), valid, pixels.astype(np.float64), end_uv)


def bilinear_points(points: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a point map at (M, 2) sub-pixel positions; NaN if a neighbour is invalid."""
    H, W = points.shape[:2]
    u0 = np.floor(uv[:, 0]).astype(np.int64)
    v0 = np.floor(uv[:, 1]).astype(np.int64)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < W) & (v0 + 1 < H)
    u0c, v0c = np.clip(u0, 0, W - 2), np.clip(v0, 0, H - 2)
    fu = (uv[:, 0] - u0c)[:, None]
    fv = (uv[:, 1] - v0c)[:, None]
    p = points.astype(np.float64)
    out = (p[v0c, u0c] * (1 - fu) * (1 - fv) + p[v0c, u0c + 1] * fu * (1 - fv) + p[v0c + 1, u0c] * (1 - fu) * fv
           + p[v0c + 1, u0c + 1] * fu * fv)
    out[~inside] = np.nan
    return out
