"""Which surface points belong to a link (paper, Fig. 3): near the link axis, inside the sphere about its
middle, within a range along the axis (clear of the neighbouring segment at each joint), away from the marker
blobs, and neither far behind the marker line (the torso, the wall) nor in front of it (another limb passing
in front)."""

from __future__ import annotations

import numpy as np

from ..calib.camera import project
from ..geometry import normalize
from ..types import CameraModel


def region_bbox(from_pt: np.ndarray, to_pt: np.ndarray, camera: CameraModel, config, margin_px: int = 8
                ) -> tuple[int, int, int, int] | None:
    """Pixel box (u0, u1, v0, v1) of the link's selection sphere; None when behind the camera."""
    mid = 0.5 * (from_pt + to_pt)
    radius = config.region_radius_factor * float(np.linalg.norm(to_pt - from_pt))
    if not np.isfinite(mid).all() or mid[2] - radius <= 0.05:
        return None
    centre = project(mid, camera)
    r_px = radius * camera.fx / (mid[2] - radius) + margin_px
    u0, u1 = int(max(0, centre[0] - r_px)), int(min(camera.width, centre[0] + r_px + 1))
    v0, v1 = int(max(0, centre[1] - r_px)), int(min(camera.height, centre[1] + r_px + 1))
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


def _distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    s = np.clip(((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[..., None] * ab), axis=-1)


def link_region(points: np.ndarray, from_pt: np.ndarray, to_pt: np.ndarray, camera: CameraModel, config,
                others: list[tuple[np.ndarray, np.ndarray]] = ()) -> np.ndarray:
    """(H, W) bool mask of the points of ``points`` (H, W, 3) that the link's twist may use.

    ``others``: (from, to) marker positions of the other links; a point nearer to one of them than to this
    link (e.g. the upper arm next to the elbow) is left to that link.
    """
    mask = np.zeros(points.shape[:2], dtype=bool)
    box = region_bbox(from_pt, to_pt, camera, config)
    if box is None:
        return mask
    u0, u1, v0, v1 = box
    p = points[v0:v1, u0:u1].astype(np.float64)
    axis = normalize(to_pt - from_pt)
    length = float(np.linalg.norm(to_pt - from_pt))
    mid = 0.5 * (from_pt + to_pt)
    rel = p - from_pt
    along = rel @ axis
    radial = rel - along[..., None] * axis
    dist = np.linalg.norm(radial, axis=-1)
    # depth of each point relative to the marker line, along the viewing direction
    foot = from_pt + along[..., None] * axis
    view = foot / np.linalg.norm(foot, axis=-1, keepdims=True)
    behind = np.sum((p - foot) * view, axis=-1)
    with np.errstate(invalid="ignore"):
        ok = (dist <= config.axis_distance_m) & (np.linalg.norm(p - mid, axis=-1) <= config.region_radius_factor * length)
        # The neighbouring segment leaves the joint at an angle, so it stays near the joint's end of the axis.
        ok &= (along >= config.along_range[0] * length) & (along <= config.along_range[1] * length)
        ok &= (behind <= config.max_behind_m) & (behind >= -config.max_in_front_m)
        ok &= np.linalg.norm(p - from_pt, axis=-1) > config.marker_exclusion_m
        ok &= np.linalg.norm(p - to_pt, axis=-1) > config.marker_exclusion_m
        if len(others):
            own = _distance_to_segment(p, from_pt, to_pt)
            for a, b in others:
                ok &= own <= _distance_to_segment(p, a, b)
    mask[v0:v1, u0:u1] = ok
    return mask
