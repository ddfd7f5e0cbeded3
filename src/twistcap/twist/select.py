"""Which surface points belong to a link (paper, Fig. 3): near the link axis, inside the sphere about its
middle, within a range along the axis (clear of the neighbouring segment at each joint), away from the marker
blobs, within a limb's width to either side of the marker line, and neither behind the limb's axis (the
torso, the wall) nor in front of the markers (another limb passing in front). A point nearer to another
link's segment is left to that link."""

from __future__ import annotations

import numpy as np

from ..calib.camera import project
from ..geometry import normalize
from .link import link_frame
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
    sub = points[v0:v1, u0:u1]
    # Cheap tests on every pixel first, the rest on the survivors only.
    axis = normalize(to_pt - from_pt)
    length = float(np.linalg.norm(to_pt - from_pt))
    mid = (0.5 * (from_pt + to_pt)).astype(np.float32)
    d_mid = sub - mid
    with np.errstate(invalid="ignore"):
        near = np.einsum("hwk,hwk->hw", d_mid, d_mid) <= (config.region_radius_factor * length) ** 2
    rows, cols = np.nonzero(near)
    p = sub[rows, cols].astype(np.float64)
    rel = p - from_pt
    along = rel @ axis
    radial = rel - along[:, None] * axis
    dist = np.sqrt(np.einsum("nk,nk->n", radial, radial))
    # Offsets from the marker line in the link frame: z_L away from the camera ("behind"), y_L to the side.
    L = link_frame(from_pt, to_pt)
    behind = radial @ L[:, 2]
    lateral = radial @ L[:, 1]
    ok = (dist <= config.axis_distance_m) & (behind <= config.max_behind_m) & (behind >= -config.max_in_front_m)
    ok &= np.abs(lateral) <= config.max_lateral_m
    # The neighbouring segment leaves the joint at an angle, so it stays near the joint's end of the axis.
    ok &= (along >= config.along_range[0] * length) & (along <= config.along_range[1] * length)
    ok &= np.linalg.norm(p - from_pt, axis=1) > config.marker_exclusion_m
    ok &= np.linalg.norm(p - to_pt, axis=1) > config.marker_exclusion_m
    if len(others) and ok.any():
        idx = np.nonzero(ok)[0]
        own = _distance_to_segment(p[idx], from_pt, to_pt)
        for a, b in others:
            keep = own <= _distance_to_segment(p[idx], a, b)
            idx, own = idx[keep], own[keep]
        ok[:] = False
        ok[idx] = True
    mask[v0 + rows[ok], u0 + cols[ok]] = True
    return mask

