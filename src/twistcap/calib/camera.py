"""Pinhole projection, unprojection and depth -> point maps.

Convention: pixel (u, v) = (column, row), integer coordinates are pixel centres (OpenCV). A point
(X, Y, Z) in the camera frame (x right, y down, z forward, metres) projects to
u = fx * X / Z + cx, v = fy * Y / Z + cy (before distortion).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from ..errors import ShapeError, check_shape
from ..types import CameraModel


def project(points: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Project camera-frame points to pixels.

    Parameters
    ----------
    points : (..., 3) float
        Metres in the camera frame.
    camera : CameraModel

    Returns
    -------
    (..., 2) float64
        (u, v); NaN for NaN input or points not in front of the camera.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.shape[-1:] != (3,):
        raise ShapeError("points", "(..., 3)", points.shape)
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = points[..., 0] / z
        y = points[..., 1] / z
    if camera.has_distortion:
        x, y = _distort(x, y, camera.distortion)
    uv = np.stack([camera.fx * x + camera.cx, camera.fy * y + camera.cy], axis=-1)
    ok = (z > 0) & np.isfinite(points).all(axis=-1)
    return np.where(ok[..., None], uv, np.nan)


def unproject(pixels: np.ndarray, depth: np.ndarray | float, camera: CameraModel) -> np.ndarray:
    """Lift pixels with depth (metres along the optical axis) to camera-frame points.

    Parameters
    ----------
    pixels : (..., 2) float
        (u, v) image coordinates.
    depth : (...) float or float
        Depth Z in metres; NaN or <= 0 gives NaN.

    Returns
    -------
    (..., 3) float64
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.shape[-1:] != (2,):
        raise ShapeError("pixels", "(..., 2)", pixels.shape)
    x, y = normalized_coordinates(pixels[..., 0], pixels[..., 1], camera)
    z = np.broadcast_to(np.asarray(depth, dtype=np.float64), x.shape)
    z = np.where(z > 0, z, np.nan)
    return np.stack([x * z, y * z, z], axis=-1)


def normalized_coordinates(u: np.ndarray, v: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised image coordinates (X/Z, Y/Z) of pixels."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if not camera.has_distortion:
        return (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    pts = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    coeffs = np.asarray(camera.distortion, dtype=np.float64)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x spells the iterative variant this way
        und = cv2.undistortPointsIter(pts, camera.matrix, coeffs, None, None, criteria)
    else:
        und = cv2.undistortPoints(pts, camera.matrix, coeffs, None, None, None, criteria)
    und = und.reshape(-1, 2)
    return und[:, 0].reshape(u.shape), und[:, 1].reshape(v.shape)


@lru_cache(maxsize=8)
def ray_map(camera: CameraModel) -> np.ndarray:
    """(H, W, 2) float32 normalised coordinates (X/Z, Y/Z) of every pixel centre (cached, read-only)."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    x, y = normalized_coordinates(u, v, camera)
    rays = np.stack([x, y], axis=-1).astype(np.float32)
    rays.setflags(write=False)
    return rays


def depth_to_points(depth: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Point map from a depth image.

    Parameters
    ----------
    depth : (H, W) uint16 or float
        uint16 values are divided by ``camera.depth_scale``; float values are metres. 0, negative and
        NaN are invalid.

    Returns
    -------
    (H, W, 3) float32
        Camera-frame metres, NaN where depth is invalid.
    """
    check_shape("depth", depth, (camera.height, camera.width))
    if depth.dtype == np.uint16:
        z = depth.astype(np.float32) * np.float32(1.0 / camera.depth_scale)
    else:
        z = depth.astype(np.float32, copy=True)
    z[~(z > 0)] = np.nan
    rays = ray_map(camera)
    points = np.empty((camera.height, camera.width, 3), dtype=np.float32)
    np.multiply(rays[..., 0], z, out=points[..., 0])
    np.multiply(rays[..., 1], z, out=points[..., 1])
    points[..., 2] = z
    return points


def metres_to_units(depth_m: np.ndarray, scale: float) -> np.ndarray:
    """uint16 depth (value = metres * scale, rounded; 0 = invalid) from metres (NaN, inf, <= 0 or too far for
    16 bits are invalid)."""
    v = np.asarray(depth_m, dtype=np.float64) * scale
    ok = np.isfinite(v) & (v >= 0.5) & (v < 65535.5)
    out = np.zeros(v.shape, dtype=np.uint16)
    out[ok] = np.rint(v[ok]).astype(np.uint16)
    return out


def points_to_depth(points: np.ndarray, camera: CameraModel) -> np.ndarray:
    """uint16 depth image (value = metres * depth_scale, 0 invalid) from a point map."""
    check_shape("points", points, (camera.height, camera.width, 3))
    return metres_to_units(points[..., 2], camera.depth_scale)


def _distort(x: np.ndarray, y: np.ndarray, coeffs: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's radial-tangential model (k1, k2, p1, p2[, k3[, k4, k5, k6]])."""
    c = list(coeffs) + [0.0] * (8 - len(coeffs))
    k1, k2, p1, p2, k3, k4, k5, k6 = c[:8]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd
