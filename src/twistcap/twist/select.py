"""Which surface points belong to a link (paper, Fig. 3): near the link axis, inside the sphere about its
middle, within a range along the axis (clear of the neighbouring segment at each joint), away from the marker
blobs, within a limb's width to either side of the marker line, and neither behind the limb's axis (the
torso, the wall) nor in front of the markers (another limb passing in front). A point nearer to another
link's segment is left to that link. Of what is left, only the points on one limb survive (:func:`limb_surface`:
their normals pass through a common axis), which drops the torso beside or behind a forearm lying against it."""

from __future__ import annotations

import numpy as np

from ..calib.camera import project
from ..geometry import normalize
from ._kernels import normal_line_peak, region_mask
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


def flow_roi(ends: tuple[np.ndarray, np.ndarray] | None, camera: CameraModel, config, margin_px: int = 24
             ) -> tuple[int, int, int, int]:
    """Pixel box (u0, u1, v0, v1) covering the selection region of a link whose two ends (from, to) are located;
    (0, 0, 0, 0) when ``ends`` is None or the region is off the image. The flow stage converts colour planes only
    inside it."""
    box = region_bbox(ends[0], ends[1], camera, config, margin_px) if ends is not None else None
    return box if box is not None else (0, 0, 0, 0)


def _distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    s = np.clip(((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[..., None] * ab), axis=-1)


def max_lateral(config) -> float:
    """How far to either side of the marker line the box reaches: wider when the limb filter cleans it up."""
    return config.max_lateral_filtered_m if config.limb_filter == "on" else config.max_lateral_m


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
    a, b = np.asarray(from_pt, dtype=np.float64), np.asarray(to_pt, dtype=np.float64)
    length = float(np.linalg.norm(b - a))
    limits = np.array([config.region_radius_factor * length, config.axis_distance_m, config.max_behind_m,
                       config.max_in_front_m, max_lateral(config), config.along_range[0] * length,
                       config.along_range[1] * length, config.marker_exclusion_m])
    ends = np.array([[o[0], o[1]] for o in others], dtype=np.float64).reshape(-1, 2, 3)
    u0, u1, v0, v1 = box
    region_mask(points, u0, u1, v0, v1, a, b, link_frame(a, b), limits, ends, mask)
    return mask


def link_region_reference(points: np.ndarray, from_pt: np.ndarray, to_pt: np.ndarray, camera: CameraModel,
                          config, others: list[tuple[np.ndarray, np.ndarray]] = ()) -> np.ndarray:
    """NumPy twin of :func:`link_region`, the reference its kernel is tested against."""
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
    ok &= np.abs(lateral) <= max_lateral(config)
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


def limb_surface(points: np.ndarray, normals: np.ndarray, axis: np.ndarray, tolerance_m: float,
                 radius_range: tuple[float, float] = (0.015, 0.075), min_points: int = 10
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Which surface points (N, 3) with unit normals (N, 3) lie on the limb about ``axis``: (N,) bool, and a
    point (3,) on the limb's axis (NaN when none was found).

    A limb is close to a cylinder (an elliptic, tapered one), so seen in the plane across its axis the normal
    lines of its surface points all pass within a few millimetres of the axis, at a limb's radius behind the
    surface, whatever part of it is visible and wherever the markers sit on it. The torso or a wall beside it
    has normals that are near parallel: their lines do not meet. Each point votes along its normal line (the
    radii in ``radius_range``) into a grid whose 3x3 blocks span two tolerances; the best-supported block,
    refined as the least-squares meeting point of the lines through it, is the axis, and a point is on the limb
    when its line passes within ``tolerance_m`` of it. Points without a normal, or with one along the axis, are
    not. When no axis finds ``min_points`` supporters whose lines cross (a flat patch's are parallel), every
    point with a normal is kept: nothing better is known.
    """
    axis = np.asarray(axis, dtype=np.float64)
    e1 = np.cross(axis, [0.0, 0.0, 1.0])
    if np.linalg.norm(e1) < 1e-6:  # the limb points at the camera: its cross-section is the image plane
        e1 = np.array([1.0, 0.0, 0.0])
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    basis = np.stack([e1, e2], axis=1)
    P = np.asarray(points, dtype=np.float64) @ basis
    N = np.asarray(normals, dtype=np.float64) @ basis
    length = np.linalg.norm(N, axis=1)
    ok = np.isfinite(P).all(axis=1) & np.isfinite(N).all(axis=1) & (length > 0.5)
    keep = np.zeros(len(P), dtype=bool)
    unknown = np.full(3, np.nan)
    if ok.sum() < min_points:
        return ok, unknown
    along = float(np.median(np.asarray(points, dtype=np.float64)[ok] @ axis))
    P, N = P[ok], N[ok] / length[ok, None]
    radii = np.arange(radius_range[0], radius_range[1] + 1e-9, 0.5 * tolerance_m)
    cell = (2.0 / 3.0) * tolerance_m  # a 3x3 box of cells spans two tolerances
    centre = normal_line_peak(np.ascontiguousarray(P), np.ascontiguousarray(N), radii, cell)

    def supporters(c: np.ndarray) -> np.ndarray:
        d = c - P
        behind = -np.einsum("nk,nk->n", d, N)  # how far behind the surface the line meets c
        off = np.abs(d[:, 0] * N[:, 1] - d[:, 1] * N[:, 0])  # how far from c the line passes
        return (off <= tolerance_m) & (behind >= radius_range[0]) & (behind <= radius_range[1])

    on = supporters(centre)
    for _ in range(2):  # the meeting point of the supporters' lines, and who supports it
        if on.sum() < min_points:
            break
        Q = np.eye(2)[None] - N[on, :, None] * N[on, None, :]
        if np.linalg.eigvalsh(Q.sum(axis=0))[0] < 0.02 * on.sum():
            return ok, unknown  # near-parallel lines (a flat patch) meet nowhere
        centre = np.linalg.solve(Q.sum(axis=0), np.einsum("nij,nj->i", Q, P[on]))
        on = supporters(centre)
    if on.sum() < min_points:
        return ok, unknown
    # A surface in front of the limb (the torso, at the serve) has normal lines through the axis too, but meets it
    # farther behind itself than the limb's radius: the supporters must agree on that radius.
    distance = np.linalg.norm(P - centre, axis=1)
    on &= np.abs(distance - float(np.median(distance[on]))) <= tolerance_m
    if on.sum() < min_points:
        return ok, unknown
    keep[np.nonzero(ok)[0][on]] = True
    return keep, basis @ centre + along * axis


def normal_line_peak_reference(P: np.ndarray, N: np.ndarray, radii: np.ndarray, cell: float) -> np.ndarray:
    """NumPy twin of ``_kernels.normal_line_peak``: the centre of the 3x3 block of cells with the most votes
    P - r N (the limb's axis in the cross-section plane, :func:`limb_surface`)."""
    from scipy.ndimage import uniform_filter

    votes = (P[:, None, :] - radii[None, :, None] * N[:, None, :]).reshape(-1, 2)
    ij = np.floor((votes - votes.min(axis=0)) / cell).astype(np.int64)
    shape = tuple(ij.max(axis=0) + 1)
    grid = np.bincount(np.ravel_multi_index(ij.T, shape), minlength=shape[0] * shape[1]).reshape(shape)
    peak = np.unravel_index(np.argmax(uniform_filter(grid.astype(np.float64), size=3, mode="constant")), shape)
    return votes.min(axis=0) + (np.array(peak) + 0.5) * cell


def limb_shell(points: np.ndarray, axis: np.ndarray, centre: np.ndarray, on_limb: np.ndarray,
               margin_m: float) -> np.ndarray:
    """(N,) bool: the points (N, 3) on the shell that the limb's points (``on_limb``, from :func:`limb_surface`)
    draw about its axis line (unit ``axis`` through ``centre``), their 5th to 95th percentile of distance from it
    widened by ``margin_m``: the limb's own points whose normals the depth noise tilted past the tolerance, not
    the torso beside it. ``on_limb`` itself where the axis is unknown."""
    if not np.isfinite(centre).all() or on_limb.sum() < 3:
        return on_limb.copy()
    d = np.asarray(points, dtype=np.float64) - centre
    distance = np.linalg.norm(d - np.outer(d @ axis, axis), axis=1)
    inner, outer = np.percentile(distance[on_limb], [5.0, 95.0])
    return on_limb | ((distance >= inner - margin_m) & (distance <= outer + margin_m))
