"""Make a second RGB-D frame from a real one by a known rigid motion (forward projection with a z-buffer).

Every valid point of the frame is moved by T and splatted into the pixel it projects to; the nearest point
wins, pixels nothing lands on stay empty (no depth, black). The new frame is an RGB-D frame like any other:
a depth per pixel, so each pixel's point lies on that pixel's viewing ray (the moved point's depth along the
ray of the pixel it landed in, as a depth sensor would report it). The result keeps the real texture,
geometry and depth noise of the original, and the true 3D flow of every original point is T applied to it.
"""

from __future__ import annotations

import numpy as np

from ..calib.camera import depth_to_points, project
from ..geometry import axis_angle_matrix, rigid
from ..types import CameraModel, Frame


def warp_frame(frame: Frame, camera: CameraModel, T: np.ndarray, *, index: int | None = None) -> Frame:
    """The frame as seen after the scene moved by the 4x4 rigid transform ``T`` (camera frame)."""
    pts = frame.points.reshape(-1, 3).astype(np.float64)
    col = frame.color.reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    moved = pts[ok] @ T[:3, :3].T + T[:3, 3]
    uv = np.rint(project(moved, camera))
    inside = np.isfinite(uv).all(axis=1)
    inside &= (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    src = np.nonzero(ok)[0][inside]
    moved, uv = moved[inside], uv[inside].astype(np.int64)
    flat = uv[:, 1] * camera.width + uv[:, 0]
    order = np.argsort(-moved[:, 2])  # far first: nearer points overwrite them
    depth = np.full(camera.height * camera.width, np.nan, dtype=np.float32)
    color = np.zeros((camera.height * camera.width, 3), dtype=np.uint8)
    depth[flat[order]] = moved[order, 2]
    color[flat[order]] = col[src[order]]
    points = depth_to_points(depth.reshape(camera.height, camera.width), camera)
    return Frame(frame.index + 1 if index is None else index, frame.time_s,
                 color.reshape(camera.height, camera.width, 3), points)


def rotation_about(axis: np.ndarray, point: np.ndarray, angle_rad: float) -> np.ndarray:
    """4x4 rotation by ``angle_rad`` about the line through ``point`` along ``axis``."""
    R = axis_angle_matrix(np.asarray(axis, float) / np.linalg.norm(axis), angle_rad)
    return rigid(R, point - R @ point)
