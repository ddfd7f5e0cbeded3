"""Twist from 3D flows: the measured angle (a robust rigid fit, split into swing and twist) and the paper's
voting rule.

The measured angle fits one rigid motion to the flows of the link's surface (RANSAC over triples, then Kabsch
on the inliers, re-selected twice; for stereo depth a joint refinement that weights the depths, see
:func:`refine_joint`) and takes its twist component about the link axis (swing-twist split).
A rigid fit does not depend on where the limb's rotation axis lies: markers sit on the skin, a few
centimetres off the axis, and that offset does not enter. Its standard error comes from the linearised
6-DoF problem with the inliers' residual scale.

The voting rule (Honda, Aoki, Koshimizu): flows in the link frame (x along the link, z away from the camera)
vote into +-x, +-y, +-z bins when a component exceeds a threshold; the link turns positively when both z
bins have votes, the smaller holds at least 10 % of the larger, and +y outvotes -y; negatively in the
mirrored case; otherwise not at all. The paper credits a constant angle per frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..geometry import axis_angle_matrix, swing_twist_angle
from ._kernels import joint_iterations as joint_iterations_kernel
from ._kernels import robust_rigid as robust_rigid_kernel


@dataclass(frozen=True)
class TwistFit:
    """A fit of the flows' motion. ``rate_rad`` is the twist increment at the inliers' mean position along the
    link (``mean_fraction``; the whole limb's when it turns rigidly); with a profile fit ``slope_rad`` is how
    much more the limb turned per unit of the link's length fraction (0 at the ``from`` marker, 1 at ``to``)."""

    rate_rad: float  # twist increment, radians (NaN when not estimated)
    stderr_rad: float
    n_flows: int  # inliers used
    inlier_fraction: float
    rotation: np.ndarray  # (3, 3) fitted rigid rotation
    translation: np.ndarray  # (3,)
    slope_rad: float = float("nan")  # d(twist increment) / d(fraction along the link); NaN: not fitted
    slope_stderr_rad: float = float("nan")
    mean_fraction: float = float("nan")
    inliers: np.ndarray | None = None  # (N,) bool over the flows given
    depth_weight: float = float("nan")  # joint fit: sigma_across / sigma_depth measured on this fit's residuals
    end_depth_m: np.ndarray | None = None  # joint fit: (N,) each end's distance along its ray as the fit puts it


_NO_FIT = TwistFit(float("nan"), float("nan"), 0, 0.0, np.eye(3), np.zeros(3))


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) minimising sum w |R p + t - q|^2 (Kabsch / Umeyama without scale)."""
    w = np.ones(len(P)) if w is None else w
    ws = w.sum()
    pc = (w[:, None] * P).sum(axis=0) / ws
    qc = (w[:, None] * Q).sum(axis=0) / ws
    H = ((P - pc) * w[:, None]).T @ (Q - qc)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, qc - R @ pc


def kabsch_batch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch for a batch of point sets (B, K, 3) -> rotations (B, 3, 3), translations (B, 3)."""
    pc, qc = P.mean(axis=1), Q.mean(axis=1)
    H = np.einsum("bki,bkj->bij", P - pc[:, None], Q - qc[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", Vt, U)))
    d[d == 0] = 1.0
    D = np.zeros_like(H)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = np.einsum("bji,bjk,blk->bil", Vt, D, U)
    return R, qc - np.einsum("bij,bj->bi", R, pc)


def random_samples(n: int, rng, hypotheses: int = 32, score_points: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC's random draws for ``n`` flows: ``hypotheses`` triples (H, 3) and the flows (P,) that score them."""
    return rng.integers(0, n, (hypotheses, 3)), rng.choice(n, min(n, score_points), replace=False)


def robust_rigid(start: np.ndarray, end: np.ndarray, triples: np.ndarray, probe: np.ndarray, threshold: float,
                 inlier_m: float, inlier_sigma: float, min_flows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NumPy reference of the robust rigid fit (``_kernels.robust_rigid`` is its numba twin): the best of the
    rigid motions of the ``triples`` (scored on the ``probe`` flows within ``threshold``), then Kabsch on its
    inliers and re-selected inliers (residuals within ``inlier_m`` or ``inlier_sigma`` robust standard
    deviations), three times at most. Returns (R, t, inliers)."""
    n = len(start)
    R, t = kabsch_batch(start[triples], end[triples])
    pred = np.einsum("bij,nj->bni", R, start[probe]) + t[:, None, :]
    best = int(np.argmax((np.linalg.norm(pred - end[probe][None], axis=2) <= threshold).sum(axis=1)))
    inliers = np.linalg.norm(start @ R[best].T + t[best] - end, axis=1) <= threshold
    if inliers.sum() < min_flows:
        inliers = np.ones(n, dtype=bool)
    for _ in range(3):  # fit, keep the inliers, refit
        R, t = kabsch(start[inliers], end[inliers])
        resid = np.linalg.norm(start @ R.T + t - end, axis=1)
        scale = 1.4826 * float(np.median(resid[inliers]))
        new = resid <= max(inlier_m, inlier_sigma * scale)
        if new.sum() < min_flows:
            break
        if np.array_equal(new, inliers):
            break
        inliers = new
    R, t = kabsch(start[inliers], end[inliers])
    return R, t, inliers


def fit_twist(start: np.ndarray, end: np.ndarray, axis: np.ndarray, config, rng=None, *,
              start_sigma: np.ndarray | None = None, end_sigma: np.ndarray | None = None,
              profile: tuple[np.ndarray, np.ndarray] | None = None,
              recent_depth_weights: Sequence[float] = (),
              start_variance_ratio: np.ndarray | None = None, trusted: np.ndarray | None = None) -> TwistFit:
    """Twist increment about unit ``axis`` (the link direction at the first frame) from flows (N, 3) -> (N, 3).

    RANSAC over triples picks the dominant rigid motion (the limb, not a neighbouring segment or a stray
    match); Kabsch on its inliers is then refined by re-selecting inliers twice. With ``config.fit_space``
    "joint" the result is refined once more by :func:`refine_joint` (``TwistConfig.for_sensor`` resolves
    "auto"; here anything but "joint" is the 3D fit). ``start_sigma`` / ``end_sigma`` (N,), the depth
    standard deviations the flow stage measured (stereo; NaN where unknown), weight the joint fit's depths.
    ``profile`` = (a point on the limb's axis (3,), each start's fraction along the link (N,)): the joint fit then
    also lets the twist vary linearly along the axis (``slope_rad``). ``recent_depth_weights``: the depth weights
    that recent fits' residuals gave (``TwistFit.depth_weight``), pooled with this fit's own where
    ``config.depth_weight`` is automatic (:func:`refine_joint`). ``start_variance_ratio`` (N,): each start depth's
    variance against a raw depth's (1; less where earlier frames were fused in, :mod:`twistcap.twist.tracker`).
    ``trusted`` (N,) bool: the flows RANSAC draws and scores its motions from, at least ``min_trusted_flows`` of
    them (the others join as inliers of the motion it finds); all where None.
    """
    n = len(start)
    if n < config.min_flows:
        return _NO_FIT
    rng = np.random.default_rng(0) if rng is None else rng
    pool = np.flatnonzero(trusted) if trusted is not None else np.arange(n)
    if len(pool) < min(config.min_trusted_flows, config.min_flows):  # too few to draw the motion from
        return _NO_FIT
    triples, probe = random_samples(len(pool), rng)
    triples, probe = pool[triples], pool[probe]
    start = np.ascontiguousarray(start, dtype=np.float64)
    end = np.ascontiguousarray(end, dtype=np.float64)
    R, t, inliers = robust_rigid_kernel(start, end, triples, probe, 1.5 * config.inlier_m, config.inlier_m,
                                        config.inlier_sigma, config.min_flows)
    slope = slope_err = mean_fraction = measured_w = float("nan")
    end_depth = None
    if config.fit_space == "joint":
        R, t, inliers, stderr, slope, slope_err, mean_fraction, measured_w, end_depth = refine_joint(
            start, end, R, t, inliers, axis, config, start_sigma=start_sigma, end_sigma=end_sigma, profile=profile,
            recent_depth_weights=recent_depth_weights, start_variance_ratio=start_variance_ratio)
    else:
        stderr = _twist_stderr(start[inliers], end[inliers], R, t, axis)
        if profile is not None:
            mean_fraction = float(np.mean(profile[1][inliers]))
    rate = swing_twist_angle(R, axis)
    return TwistFit(rate, stderr, int(inliers.sum()), float(inliers.mean()), R, t, slope, slope_err, mean_fraction,
                    inliers, measured_w, end_depth)


def _across_basis(ray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.cross(ray, np.array([0.0, 1.0, 0.0]))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    return a, np.cross(ray, a)


def _skew_minus(P: np.ndarray) -> np.ndarray:
    """-[P]x for (N, 3) P: the derivative of exp(w) P with respect to w."""
    S = np.zeros((len(P), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = P[:, 2], -P[:, 1]
    S[:, 1, 0], S[:, 1, 2] = -P[:, 2], P[:, 0]
    S[:, 2, 0], S[:, 2, 1] = P[:, 1], -P[:, 0]
    return S


def _depth_weight(e: np.ndarray, ray: np.ndarray, a: np.ndarray, b: np.ndarray, inliers: np.ndarray,
                  start_ratio: float = 1.0) -> float:
    """sigma_across / sigma_depth of a raw depth from the 3D fit's residuals ``e`` (N, 3): medians of the
    components across and along the end rays; the along component holds two depth errors (start and end, the
    start's variance ``start_ratio`` times a raw depth's), hence sqrt(1 + start_ratio)."""
    e, ray, a, b = e[inliers], ray[inliers], a[inliers], b[inliers]
    along = np.median(np.abs(np.sum(e * ray, axis=1)))
    across = np.median(np.abs(np.concatenate([np.sum(e * a, axis=1), np.sum(e * b, axis=1)])))
    return float(np.clip(np.sqrt(1.0 + start_ratio) * across / max(along, 1e-9), 0.05, 1.0))


def _relative_precision(sigma: np.ndarray | None, n: int) -> np.ndarray:
    """median(sigma) / sigma per flow, clipped to [1/4, 4]; 1 where sigma is unknown."""
    if sigma is None or not np.isfinite(sigma).any():
        return np.ones(n)
    rel = np.nanmedian(sigma) / sigma
    return np.where(np.isfinite(rel), np.clip(rel, 0.25, 4.0), 1.0)


def refine_joint(start: np.ndarray, end: np.ndarray, R: np.ndarray, t: np.ndarray, inliers: np.ndarray,
                 axis: np.ndarray, config, iterations: int = 5, *, start_sigma: np.ndarray | None = None,
                 end_sigma: np.ndarray | None = None, profile: tuple[np.ndarray, np.ndarray] | None = None,
                 recent_depth_weights: Sequence[float] = (), start_variance_ratio: np.ndarray | None = None):
    """Maximum-likelihood rigid motion with each flow's start depth as an unknown (two-view bundle adjustment).

    The start pixel's viewing ray is exact (it is where the invisible marker was sampled); its depth and the
    end's depth are two noisy measurements, the end's image position a precise one. Each flow's point is
    s_i d_i on its start ray, with s_i fitted alongside (R, t) to: the measured start depth, the end's
    position across its ray and the end's depth along it, depths weighted by w = sigma_across / sigma_depth.
    Unlike a fit that takes the start points as exact, the depth noise then neither enters the motion one to
    one (3D Kabsch) nor biases the rate low through the lever arms (a PnP step). The per-flow unknowns are
    eliminated in closed form (Schur complement). Where the flow stage measured each depth's standard deviation
    (``start_sigma``, ``end_sigma``), a depth's weight is w times median(sigma) / sigma: w keeps the scale the
    residuals show, the ratio says which depths are better than others.

    With ``profile`` = (a point c on the limb's axis, each start's fraction f_i along the link), each start is
    first turned about the axis line by gamma (f_i - mean f) before the rigid motion: a twist that grows along
    the limb, as a forearm's skin does, with gamma (the slope) a seventh unknown.

    With ``config.depth_weight`` < 0, w is the median of this fit's own estimate and ``recent_depth_weights``
    (earlier fits' own). The ratio of the two noise levels is the sensor's and the scene's, not the frame's: one
    fit's estimate from its residuals scatters by 2-3x between frames, and a weight fitted per fit moved the gain
    with the sleeve's print (docs/history.md, 2026-12-17 (evening)).

    ``start_variance_ratio`` q_i (N,): a start depth's variance against a raw depth's (the end's); its weight is
    then w / sqrt(q_i), and w is measured for a raw depth.

    Returns (R, t, inliers, twist standard error, slope, slope standard error, mean fraction of the inliers, the
    w this fit's residuals give, each end's distance along its ray as the fit puts it (N,)).
    """
    d = start / np.linalg.norm(start, axis=1, keepdims=True)  # start rays
    s = np.linalg.norm(start, axis=1)  # distances along them: the per-flow unknowns
    s_meas = s.copy()
    ray = end / np.linalg.norm(end, axis=1, keepdims=True)
    a, b = _across_basis(ray)
    n = len(start)
    q = np.ones(n) if start_variance_ratio is None else np.asarray(start_variance_ratio, dtype=np.float64)
    measured_w = _depth_weight(start @ R.T + t - end, ray, a, b, inliers, float(np.median(q[inliers])))
    w = float(config.depth_weight)
    if w < 0:
        w = float(np.median([measured_w, *recent_depth_weights]))
    ws = w * _relative_precision(start_sigma, n) / np.sqrt(q)  # per-flow depth weights
    we = w * _relative_precision(end_sigma, n)
    B = np.ascontiguousarray(np.stack([a, b, we[:, None] * ray], axis=1))  # (N, 3, 3) residual directions, end
    end = np.ascontiguousarray(end, dtype=np.float64)
    axis = np.ascontiguousarray(axis, dtype=np.float64)
    if profile is not None:
        centre = np.ascontiguousarray(profile[0], dtype=np.float64)
        mean_fraction = float(np.mean(profile[1][inliers]))
        xi = np.ascontiguousarray(profile[1] - mean_fraction, dtype=np.float64)
    else:
        centre, xi, mean_fraction = np.zeros(3), np.zeros(n), float("nan")
    k = 7 if profile is not None else 6  # unknowns: rotation, translation (and the slope)
    H, rhs = np.zeros((7, 7)), np.zeros(7)
    r, Jtg, gtr, gg = np.zeros((n, 4)), np.zeros((n, 7)), np.zeros(n), np.zeros(n)
    # Four residuals per flow (metres): start depth (weighted), end across its ray (2), end depth (weighted);
    # the normal equations for (rotation, translation[, slope]) with each flow's own s_i eliminated (Schur).
    R, t, inliers, gamma, solved, s_fit = joint_iterations_kernel(
        d, s, s_meas, np.ascontiguousarray(R, dtype=np.float64), np.ascontiguousarray(t, dtype=np.float64), end, B,
        np.ascontiguousarray(ws, dtype=np.float64), np.ascontiguousarray(inliers), axis, centre, xi, k, iterations,
        float(config.inlier_m), float(config.inlier_sigma), int(config.min_flows), H, rhs, r, Jtg, gtr, gg)
    stderr = slope_err = float("nan")
    if solved:
        sigma2 = float(np.sum(r[inliers] ** 2)) / max(3 * int(inliers.sum()) - k, 1)
        try:
            cov = np.linalg.inv(H[:k, :k]) * sigma2
            stderr = float(np.sqrt(max(axis @ cov[:3, :3] @ axis, 0.0)))
            if k == 7:
                slope_err = float(np.sqrt(max(cov[6, 6], 0.0)))
        except np.linalg.LinAlgError:
            pass
    fitted = s_fit[:, None] * d  # the fitted starts (turned by the profile, if fitted), moved to the end
    if k == 7:
        turn = axis_angle_matrix(np.broadcast_to(axis, (n, 3)), gamma * xi)
        fitted = np.einsum("nij,nj->ni", turn, fitted - centre) + centre
    fitted = fitted @ R.T + t
    end_depth = np.sum(fitted * ray, axis=1)
    return (R, t, inliers, stderr, (gamma if k == 7 else float("nan")), slope_err, mean_fraction, measured_w,
            end_depth)


def normal_equations(d, s, s_meas, R, t, end, B, ws, inliers, axis=None, centre=None, xi=None, gamma=0.0):
    """NumPy reference of the joint fit's Gauss-Newton step (``_kernels.normal_equations`` is its numba twin):
    residuals r (N, 4) and, with each flow's own unknown s_i eliminated, H (7, 7) and rhs (7,) over the inliers,
    plus the per-flow Jtg (N, 7), gtr (N,), gg (N,) that update the s_i. Returns (H, rhs, r, Jtg, gtr, gg)."""
    n = len(d)
    axis = np.array([1.0, 0.0, 0.0]) if axis is None else axis
    centre = np.zeros(3) if centre is None else centre
    xi = np.zeros(n) if xi is None else xi
    turn = axis_angle_matrix(np.broadcast_to(axis, (n, 3)), gamma * xi)  # (N, 3, 3)
    X = s[:, None] * d
    V = np.einsum("nij,nj->ni", turn, X - centre)
    Y = V + centre
    RY = Y @ R.T
    r = np.concatenate([(ws * (s - s_meas))[:, None], np.einsum("nij,nj->ni", B, RY + t - end)], axis=1)
    Jg = np.zeros((n, 4, 7))  # for (rotation, translation, slope)
    Jg[:, 1:, :3] = B @ _skew_minus(RY)
    Jg[:, 1:, 3:6] = B
    Jg[:, 1:, 6] = np.einsum("nij,nj->ni", B, (np.cross(axis, V) * xi[:, None]) @ R.T)
    g = np.zeros((n, 4))  # for the flow's own s_i
    g[:, 0] = ws
    g[:, 1:] = np.einsum("nij,nj->ni", B, np.einsum("nij,nj->ni", turn, d) @ R.T)
    m = inliers
    gg = np.sum(g * g, axis=1)
    Jtg = np.einsum("nki,nk->ni", Jg, g)
    Jtr = np.einsum("nki,nk->ni", Jg, r)
    gtr = np.sum(g * r, axis=1)
    H = np.einsum("nki,nkj->ij", Jg[m], Jg[m]) - np.einsum("ni,nj->ij", Jtg[m] / gg[m, None], Jtg[m])
    rhs = Jtr[m].sum(axis=0) - (Jtg[m] * (gtr[m] / gg[m])[:, None]).sum(axis=0)
    return H, rhs, r, Jtg, gtr, gg


def _twist_stderr(P: np.ndarray, Q: np.ndarray, R: np.ndarray, t: np.ndarray, axis: np.ndarray) -> float:
    """Standard error of the twist from the linearised rigid fit: residuals r = theta x (p - c) + delta."""
    Pp = P @ R.T + t
    r = Q - Pp
    d = Pp - Pp.mean(axis=0)
    n = len(P)
    A = np.zeros((3 * n, 6))
    A[0::3, 1], A[0::3, 2] = d[:, 2], -d[:, 1]
    A[1::3, 0], A[1::3, 2] = -d[:, 2], d[:, 0]
    A[2::3, 0], A[2::3, 1] = d[:, 1], -d[:, 0]
    A[0::3, 3] = A[1::3, 4] = A[2::3, 5] = 1.0
    sigma2 = float(np.sum(r * r)) / max(3 * n - 6, 1)
    try:
        cov = np.linalg.inv(A.T @ A) * sigma2
    except np.linalg.LinAlgError:
        return float("nan")
    return float(np.sqrt(max(axis @ cov[:3, :3] @ axis, 0.0)))


@dataclass(frozen=True)
class Votes:
    counts: dict  # '+x', '-x', '+y', '-y', '+z', '-z' -> int
    direction: int


def vote(local_flows: np.ndarray, config) -> Votes:
    """The paper's rule on (N, 3) flows expressed in the link frame (x_L, y_L, z_L)."""
    thr = config.vote_threshold_m
    counts = {}
    for k, axis in enumerate("xyz"):
        c = local_flows[:, k]
        counts[f"+{axis}"] = int(np.sum(c > thr))
        counts[f"-{axis}"] = int(np.sum(c < -thr))
    zp, zm = counts["+z"], counts["-z"]
    direction = 0
    if zp > 0 and zm > 0 and min(zp, zm) >= config.vote_min_ratio * max(zp, zm):
        if counts["-y"] < counts["+y"]:
            direction = 1
        elif counts["+y"] < counts["-y"]:
            direction = -1
    return Votes(counts, direction)
