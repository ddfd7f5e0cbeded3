"""3D marker position from the points of its blob.

A sphere's visible points lie on the cap facing the camera, in front of its centre. For a whole,
unoccluded blob seen from afar, the pixel-averaged centroid sits 2R/3 in front of the centre: pixels
sample the projected disc uniformly, and the cap's depth above the centre at disc radius rho is
sqrt(R^2 - rho^2), whose mean over the disc is (1 / (pi R^2)) * int_0^R sqrt(R^2 - rho^2) 2 pi rho drho
= 2R/3. That is 13.3 mm for a 2 cm marker. Rim pixels lost to invalid depth or occlusion change the
offset (dropping the rim, the oldest points on the cap, moves the mean forward), so instead of a
fixed shift we fit a sphere of the known radius to the points that are there, starting from the
centroid moved back by 2R/3 along its viewing ray.
"""

from __future__ import annotations

import cv2
import numpy as np


def _median(x: np.ndarray) -> float:
    """Upper median of a non-empty 1-D array (np.partition: ~10x faster than np.median on blob sizes)."""
    k = len(x) // 2
    return float(np.partition(x, k)[k])


def _solve3(A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Solve a symmetric 3x3 system by cofactors (np.linalg.solve costs more than the fit on 3x3)."""
    (a, b_, c), (_, d, e), (_, _, f) = A.tolist()
    co = (d * f - e * e, c * e - b_ * f, b_ * e - c * d, a * f - c * c, b_ * c - a * e, a * d - b_ * b_)
    det = a * co[0] + b_ * co[1] + c * co[2]
    if abs(det) < 1e-18:
        return None
    x, y, z = b.tolist()
    return np.array([co[0] * x + co[1] * y + co[2] * z, co[1] * x + co[3] * y + co[4] * z,
                     co[2] * x + co[4] * y + co[5] * z]) / det


def robust_points(points: np.ndarray, outlier_m: float) -> np.ndarray:
    """Valid rows of (N, 3) ``points`` within ``outlier_m`` of the median depth."""
    z = points[:, 2]
    valid = z == z  # not NaN
    if not valid.all():
        points = points[valid]
        z = points[:, 2]
    if len(z) < 3:
        return points
    keep = np.abs(z - _median(z)) <= outlier_m
    return points if keep.all() else points[keep]


def fit_sphere_known_radius(points: np.ndarray, radius: float, initial: np.ndarray, *,
                            iterations: int = 3) -> np.ndarray:
    """Centre of the sphere of ``radius`` that best fits (N, 3) ``points`` (Gauss-Newton on the
    distances |p - c| - R), from ``initial``. Points far off the fitted sphere (flying pixels at the
    rim) are dropped after the first step."""
    c = np.asarray(initial, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    for it in range(iterations):
        d = p - c
        dist = np.sqrt((d * d).sum(axis=1))
        np.maximum(dist, 1e-9, out=dist)
        u = d / dist[:, None]
        r = dist - radius
        if it == 0 and len(p) > 12:
            dev = np.abs(r - _median(r))
            keep = dev <= max(4.0 * 1.4826 * _median(dev), 0.002)
            if not keep.all() and keep.sum() >= 6:
                u, r, p = u[keep], r[keep], p[keep]
        step = _solve3(u.T @ u, u.T @ r)
        if step is None:
            break
        c = c + step
        if float(step @ step) < 1e-14:
            break
    return c


def marker_position(points: np.ndarray, *, radius_m: float | None = None, outlier_m: float = 0.03) -> np.ndarray:
    """Marker centre (3,) in metres from the (N, 3) points of its blob; NaN when no point is valid.

    Without ``radius_m`` this is the paper's mean of the blob's 3D points, M = (1/S) sum m_ij (after
    rejecting points far from the median depth); with it, the surface bias is corrected (module doc).
    """
    pts = robust_points(points, outlier_m)
    if len(pts) == 0:
        return np.full(3, np.nan)
    mean = pts.sum(axis=0, dtype=np.float64) / len(pts)
    if radius_m is None or len(pts) < 6:
        return mean
    ray = mean / float(np.sqrt(mean @ mean))
    start = mean + (2.0 * radius_m / 3.0) * ray
    centre = fit_sphere_known_radius(pts, radius_m, start)
    # A sliver of a sphere (a marker almost hidden) can send the fit astray: the centre cannot lie farther
    # than a radius from the points' mean. Keep the plain shift then.
    return centre if float(np.linalg.norm(centre - mean)) <= radius_m else start


def depth_on_ray(points: np.ndarray, ray: np.ndarray, radius: float, initial: float, *, iterations: int = 4,
                 outlier_m: float = 0.03) -> float:
    """Distance t along the unit viewing ``ray`` (3,) of the centre of the sphere of ``radius`` that best fits the
    (N, 3) ``points`` when the centre is constrained to that ray (Gauss-Newton from ``initial``). NaN without
    valid points.

    The ray through the blob's image centroid is where a sphere's centre is (its image is centred on the centre's
    projection to within (R/Z)^2), and that centroid comes from the colours, not from the depths. A free sphere
    fit moves its centre sideways with the depth noise across the cap: a window-matching sensor's correlated
    noise tilts the whole cap, and the free fit's error was 1.5-2.6 mm across the ray against 1.0-1.9 mm along it
    on the synthetic markers at 1.2-1.5 m.

    Each point's residual is taken along its own viewing ray, where a depth sensor's error lies: its measured
    range against the range at which that ray meets the sphere. The distance to the sphere's surface, |p - c| - R,
    grows with the square of a depth error wherever the surface is oblique to the ray, whichever the error's sign,
    so a fit of it pulled the centre towards the camera (0.1-0.25 mm at 1.2-1.45 m, 0.3-0.7 mm at 1.8 m on the
    synthetic markers; 1.0 mm on a cap with 4.9 mm of independent noise, tests/test_markers_centroid.py). Rays
    that pass the centre farther than 0.8 R (the rim, where the range changes fastest with t) are left out; with
    fewer than three others the surface distance is fitted instead."""
    pts = robust_points(points, outlier_m)
    if len(pts) == 0:
        return float("nan")
    rng = np.sqrt((pts * pts).sum(axis=1))
    cos = (pts @ ray) / rng  # each point's ray against the centre's
    sin2 = np.maximum(1.0 - cos * cos, 0.0)
    t = float(initial)
    for _ in range(iterations):
        disc = radius * radius - t * t * sin2  # > 0 where the ray meets the sphere
        use = disc > (0.6 * radius) ** 2  # within 0.8 R of the centre
        if use.sum() >= 3:
            root = np.sqrt(disc[use])
            r = rng[use] - (t * cos[use] - root)  # measured range minus the near intersection's
            j = cos[use] + t * sin2[use] / root  # d(range)/dt
        else:
            d = pts - t * ray
            dist = np.maximum(np.sqrt((d * d).sum(axis=1)), 1e-9)
            r = radius - dist
            j = (d @ ray) / dist
        jj = float(j @ j)
        if jj <= 0:
            break
        step = float(j @ r) / jj
        t += step
        if abs(step) < 1e-7:
            break
    return t


_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))
_REACH = 3  # pixels looked across beside a blob's edge for a depth
_MIN_SECTORS = 4  # of 30 degrees, that the fitted outline must reach into


def hidden_disc_centre(rows: np.ndarray, cols: np.ndarray, points: np.ndarray, radius_px: float, depth_m: float,
                       margin_m: float) -> tuple[float, float] | None:
    """Image centre (u, v) of a partly hidden marker from the part of its outline that shows; None when the blob
    (pixel ``rows``, ``cols``) is not partly hidden, or too little of its outline shows.

    A sphere's image is a disc of radius ``radius_px`` about the projection of its centre, and the centroid of the
    pixels that show is off that centre by up to a radius when something in front hides part of it (a walk's
    elbow behind the torso: 2-3 px, 4-8 mm). The blob's boundary pixels are of two kinds: on the outline, where
    the pixel beside it outside the blob lies behind the marker (``depth_m``, its centre's depth, less
    ``margin_m``), and on the occluder's edge, where it lies in front, or at the image border; a circle of the
    known radius is fitted to the outline pixels (Gauss-Newton), and outline pixels well inside the circle (an
    occluder without valid depth) are dropped in turn. A blob with no occluder edge and clear of the border is
    whole, and its centroid is the better centre (pixel counts average out the edge's quantisation)."""
    points = np.asarray(points)
    H, W = points.shape[:2]
    pad = _REACH + 1
    r0, c0 = int(rows.min()) - pad, int(cols.min()) - pad
    mask = np.zeros((int(rows.max()) - r0 + pad + 1, int(cols.max()) - c0 + pad + 1), np.uint8)
    mask[rows - r0, cols - c0] = 1
    edge = mask & (1 - cv2.erode(mask, np.ones((3, 3), np.uint8), borderValue=0))
    ey, ex = np.nonzero(edge)
    gy, gx = ey + r0, ex + c0
    depth = np.full(mask.shape, np.nan)  # the point map's depths over the mask, NaN off the image
    y0, y1, x0, x1 = max(r0, 0), min(r0 + mask.shape[0], H), max(c0, 0), min(c0 + mask.shape[1], W)
    depth[y0 - r0:y1 - r0, x0 - c0:x1 - c0] = points[y0:y1, x0:x1, 2]
    on_border = (gy <= 0) | (gx <= 0) | (gy >= H - 1) | (gx >= W - 1)
    in_front = np.zeros(len(gy), bool)
    behind = np.zeros(len(gy), bool)
    for dy, dx in _NEIGHBOURS:
        # the first pixel with a depth outside the blob in this direction (silhouettes often have none)
        todo = np.ones(len(gy), bool)
        for k in range(1, _REACH + 1):
            outside = mask[ey + k * dy, ex + k * dx] == 0
            z = depth[ey + k * dy, ex + k * dx]
            seen = todo & outside & (z == z)
            in_front |= seen & (z < depth_m - margin_m)
            behind |= seen & (z >= depth_m - margin_m)
            todo &= ~seen & outside
    if in_front.sum() < 2 and not on_border.any():
        return None  # whole
    outline = behind & ~in_front & ~on_border
    x, y = gx[outline].astype(np.float64), gy[outline].astype(np.float64)
    if len(x) < 8:
        return None
    r = radius_px - 0.5  # boundary pixels' centres lie half a pixel inside the outline
    centre = np.array([cols.mean(), rows.mean()], dtype=np.float64)
    use = np.ones(len(x), bool)
    for _ in range(6):
        for _ in range(5):
            dx, dy = x[use] - centre[0], y[use] - centre[1]
            dist = np.maximum(np.hypot(dx, dy), 1e-9)
            jx, jy, res = dx / dist, dy / dist, dist - r  # (jx, jy) = d(dist)/d(-centre)
            a, b, c = float(jx @ jx), float(jx @ jy), float(jy @ jy)
            det = a * c - b * b
            if not det > 1e-12:
                return None
            sx, sy = float(jx @ res), float(jy @ res)
            step = np.array([c * sx - b * sy, a * sy - b * sx]) / det
            centre += step
            if float(step @ step) < 1e-8:
                break
        keep = np.hypot(x - centre[0], y - centre[1]) > r - 1.0
        if keep.sum() < 8 or np.array_equal(keep, use):
            break
        use = keep
    # an arc too short to fix a circle (a marker all but hidden): its centre is a guess
    sectors = np.unique((np.arctan2(y[use] - centre[1], x[use] - centre[0]) // (np.pi / 6)).astype(int))
    if len(sectors) < _MIN_SECTORS or np.hypot(centre[0] - cols.mean(), centre[1] - rows.mean()) > radius_px:
        return None
    return float(centre[0]), float(centre[1])
