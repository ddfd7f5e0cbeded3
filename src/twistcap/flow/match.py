"""3D flow of invisible markers: sample surface points, describe them by HCH, find them in the next frame.

Matching searches, for each invisible marker of frame a, the surface points of frame b within a 3D search
radius of its predicted position (unmoved by default; the twist stage predicts with the link's rigid motion
and last twist rate). The best candidate minimises the histogram distance; a coarse grid is refined by
one-pixel hill climbing and a parabola through the distances of the four neighbours. A match is rejected
when it is not clearly better than the runner-up away from it (ratio test), when its distance is large, or
when searching back from it in frame a does not return to the start (forward-backward check). Start and end
3D points are where the viewing rays meet the planes fitted to the neighbourhoods, which averages the depth
noise of some fifty points; the planes are fitted with the noise along the rays, where a depth sensor has it.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from ..calib.camera import normalized_coordinates, project
from ..config import FlowConfig
from ..errors import ShapeError
from ..types import CameraModel, Flow3D
from . import _coherence_kernels as CK
from . import _hch_kernels as HK
from . import _lk_kernels as LK
from . import _surface_kernels as SK
from .hch import FlowFrame, total_weight
from .lk import gradients


def describe_pixels(ff: FlowFrame, pixels: np.ndarray) -> np.ndarray:
    """Cache slots of integer ``pixels`` (M, 2) in ``ff`` (descriptors computed as needed)."""
    cache = ff.cache
    cache.reserve(len(pixels))
    slots = np.empty(len(pixels), dtype=np.int64)
    HK.describe_many(ff.points, ff.colors, ff.fx, pixels[:, 0].astype(np.int64), pixels[:, 1].astype(np.int64),
                    cache.params, cache.slots, cache.store, cache.planes, cache.ok, cache.count, slots)
    return slots


def _with_room(cache, run, estimate: int):
    """Run a kernel call that fills ``cache``; if the cache ran full, grow it and run again (the
    descriptors already computed stay cached, so the repeat only does the remainder)."""
    cache.reserve(estimate)
    while True:
        result = run()
        if not cache.full:
            return result
        cache.reserve(len(cache.store))


def hch_flow(ff_a: FlowFrame, ff_b: FlowFrame, pixels: np.ndarray, camera: CameraModel, config: FlowConfig, *,
             predicted: np.ndarray | None = None, motion: np.ndarray | None = None) -> Flow3D:
    """3D flow from frame a to frame b of the invisible markers at integer ``pixels`` (M, 2) of frame a.

    Parameters
    ----------
    predicted : (M, 3) float, optional
        Expected position of each marker in frame b (metres, camera frame); default: where it was, or where
        ``motion`` takes it.
    motion : (4, 4) float, optional
        The surface's predicted rigid motion from frame a to b (camera frame). Lucas-Kanade windows follow it
        (``flow.lk_warp``): each window pixel is compared where this motion takes it relative to the centre.

    Returns
    -------
    Flow3D
        ``start`` and ``end`` (M, 3) metres; ``score`` the histogram distance; ``valid`` the accepted matches;
        ``start_px`` / ``end_px`` image positions (end sub-pixel).
    """
    pixels = np.asarray(pixels)
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise ShapeError("pixels", "(M, 2)", pixels.shape)
    pixels = pixels.astype(np.int64)
    M = len(pixels)
    hc = config.hch
    slots_a = describe_pixels(ff_a, pixels)
    ca = ff_a.cache
    valid = ca.ok[slots_a].copy()
    desc_a = np.ascontiguousarray(ca.store[slots_a])
    start = _lift(ff_a, pixels, ff_a.rays[pixels[:, 1], pixels[:, 0]], hc)
    if predicted is None and motion is not None:
        predicted = start @ motion[:3, :3].T + motion[:3, 3]
    pred = start if predicted is None else np.asarray(predicted, dtype=np.float64)
    if pred.shape != (M, 3):
        raise ShapeError("predicted", f"({M}, 3)", pred.shape)
    pred_uv = project(pred, camera)
    radius_px = config.search_radius_m * camera.fx / pred[:, 2]
    radius_px = np.where(valid & np.isfinite(radius_px), radius_px, 0.0)
    cb = ff_b.cache
    mode = int(cb.params[HK.P_DIST])
    W = total_weight(hc)
    gate = 1.5 * config.search_radius_m

    def search(idx: np.ndarray, climb: int, parabola: bool):
        n = len(idx)
        uv, d1, d2, slot = np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n, dtype=np.int64)

        def run():
            HK.match(desc_a[idx], pred_uv[idx], pred[idx], radius_px[idx], gate, config.coarse_step_px, climb,
                    parabola, cb.params, mode, W, ff_b.points, ff_b.colors, ff_b.fx, cb.slots, cb.store, cb.planes,
                    cb.ok, cb.count, uv, d1, d2, slot)
        _with_room(cb, run, 16 * n + 1024)
        return uv, d1, d2, slot

    # 1. HCH on the coarse grid: which surface point it is, anywhere in the search radius.
    everyone = np.arange(M)
    end_uv, d1, d2, slot_b = search(everyone, 0, False)
    valid &= (slot_b >= 0) & (d1 <= config.max_distance)
    accepted = np.zeros(M, dtype=bool)
    # 2. Below the grid step: Lucas-Kanade from the HCH match, kept when it retraces its steps.
    if config.refine == "lk" and valid.any():
        lk_uv, lk_ok, edge = _refine_lk(ff_a, ff_b, pixels, end_uv, valid, config,
                                        pred_uv if predicted is not None else None, camera, motion)
        end_uv = np.where(lk_ok[:, None], lk_uv, end_uv)
        accepted |= lk_ok
        valid &= ~edge
    # 3. HCH alone (refine = parabola / none, or, with hch_fallback, where Lucas-Kanade had no texture to
    #    work with): hill climb and parabola on the distance surface, then the ratio and forward-backward
    #    tests. Measured on the synthetic sleeves these flows are three times less accurate than refined
    #    ones (median 2.1 mm against 0.6 mm), hence off by default.
    rest = np.nonzero(valid & ~accepted)[0] if config.refine != "lk" or config.hch_fallback else np.zeros(0, int)
    if len(rest):
        parabola = config.refine != "none"
        uv, r1, r2, rslot = search(rest, 3 * config.coarse_step_px, parabola)
        ok = (rslot >= 0) & (r1 <= config.max_distance) & (r1 < config.ratio * r2)
        if config.fb_tolerance_px > 0:
            ok &= _back_check(ff_a, cb, pixels[rest], np.where(ok, rslot, -1), config, mode, W)
        end_uv[rest] = uv
        d1[rest] = r1
        accepted[rest[ok]] = True
    valid &= accepted
    end = np.full((M, 3), np.nan)
    sel = valid & np.isfinite(end_uv).all(axis=1)
    if sel.any():
        # End point: the plane of the neighbourhood at the nearest pixel, met by the sub-pixel viewing ray.
        x, y = normalized_coordinates(end_uv[sel, 0], end_uv[sel, 1], camera)
        end[sel] = _lift(ff_b, np.rint(end_uv[sel]), np.stack([x, y], axis=-1), hc)
    start_sigma = end_sigma = np.full(M, np.nan)  # depth standard deviations: known on stereo frames
    if ff_a.stereo_q is not None and ff_b.stereo_q is not None:
        h, tol = config.stereo_lk_half_window_px, config.stereo_lk_depth_tol_m
        start, start_sigma = stereo_refined(ff_a, pixels.astype(np.float64), start, h, tol)
        end, end_sigma = stereo_refined(ff_b, end_uv, end, h, tol)
    valid &= np.isfinite(end).all(axis=1) & np.isfinite(start).all(axis=1)
    if config.coherence_px > 0:
        valid &= coherent(start, end_uv - pixels, valid, config.coherence_px, config.coherence_neighbours)
    return Flow3D(start, end, d1, valid, pixels.astype(np.float64), end_uv, start_sigma, end_sigma)


def _fit_surfaces(ff: FlowFrame, pixels: np.ndarray, hch, rays: np.ndarray,
                  step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The local quadric surface (``_surface_kernels``) of ``ff``'s points around each (N, 2) whole pixel, (N, 15),
    and where the viewing ``rays`` (N, 2, normalised) meet its plane, (N, 3): one neighbourhood gather for both,
    of every ``step``-th pixel in each direction."""
    pixels = np.asarray(pixels, dtype=np.int64)
    surfaces, lifted = np.empty((len(pixels), SK.SURFACE_SIZE)), np.empty((len(pixels), 3))
    SK.fit_surfaces(ff.points, ff.fx, np.ascontiguousarray(pixels[:, 0]), np.ascontiguousarray(pixels[:, 1]),
                    np.ascontiguousarray(rays, dtype=np.float64), hch.radius_m, hch.min_points, surfaces, lifted, step)
    return surfaces, lifted


def _warp_surfaces(ff: FlowFrame, pixels: np.ndarray, config: FlowConfig) -> np.ndarray:
    """The quadric surfaces (N, 15) that Lucas-Kanade's windows are warped on, fitted within
    ``lk_warp_radius_m`` of each whole pixel (N, 2). The wider neighbourhood is gathered as sparsely as it is wider
    than the descriptor's, so it holds about as many points: a sensor's depth errors are shared by neighbouring
    pixels, and the full grid cost four times the points for little more averaging."""
    hch = replace(config.hch, radius_m=config.lk_warp_radius_m)
    step = max(1, round(config.lk_warp_radius_m / config.hch.radius_m))
    return _fit_surfaces(ff, pixels, hch, ff.rays[pixels[:, 1], pixels[:, 0]], step)[0]


def _lift(ff: FlowFrame, pixels: np.ndarray, rays: np.ndarray, hch) -> np.ndarray:
    """(N, 3): where the viewing ``rays`` (N, 2, normalised) meet the plane of ``ff``'s points around each (N, 2)
    whole pixel, fitted along the rays (``_surface_kernels.lift_on_rays``); NaN where it has too few points."""
    pixels = np.asarray(pixels, dtype=np.int64)
    out = np.empty((len(pixels), 3))
    SK.lift_on_rays(ff.points, ff.fx, np.ascontiguousarray(pixels[:, 0]), np.ascontiguousarray(pixels[:, 1]),
                    np.ascontiguousarray(rays, dtype=np.float64), hch.radius_m, hch.min_points, out)
    return out


def stereo_refined(ff: FlowFrame, uv: np.ndarray, points: np.ndarray, half: int, depth_tol_m: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Stereo frames: re-measure the depth of (M, 3) ``points`` seen at ``uv`` by sub-pixel Lucas-Kanade
    along the rectified rows (slanted window, :func:`twistcap.flow.lk.stereo_lk_reference`), starting from
    the disparity the points imply. Returns the points and each one's depth standard deviation (metres,
    from the window's residual and its Gauss-Newton normal matrix; NaN where not refined)."""
    Q = ff.stereo_q
    fb = Q[2, 3] / Q[3, 2]  # f * B (Q[3, 2] = -1 / Tx, Q[2, 3] = f; Tx < 0 for OpenCV's right camera)
    out = points.copy()
    sigma = np.full(len(points), np.nan)
    sel = np.nonzero(np.isfinite(points).all(axis=1) & np.isfinite(uv).all(axis=1))[0]
    if not len(sel):
        return out, sigma
    d0 = np.abs(fb) / points[sel, 2]
    d = np.empty(len(sel))
    var = np.empty(len(sel))
    ok = np.zeros(len(sel), dtype=np.bool_)
    LK.stereo_lk(ff.lightness_f32, ff.right_lightness, ff.points[..., 2], uv[sel, 0].astype(np.float64),
                uv[sel, 1].astype(np.float64), d0, half, depth_tol_m, 10, d, ok, var)
    homog = np.stack([uv[sel, 0], uv[sel, 1], d, np.ones(len(sel))], axis=1) @ Q.T
    refined = homog[:, :3] / homog[:, 3:]
    out[sel[ok]] = refined[ok]
    # z = fB / d, so sigma_z = z^2 / |fB| * sigma_d.
    sigma[sel[ok]] = refined[ok, 2] ** 2 / abs(fb) * np.sqrt(var[ok])
    return out, sigma


def coherent(start: np.ndarray, motion_px: np.ndarray, valid: np.ndarray, tolerance_px: float, k: int) -> np.ndarray:
    """True where an image motion agrees with the median motion of its ``k`` nearest accepted neighbours (in 3D,
    so that neighbours lie on the same surface): within ``tolerance_px``, or three robust standard deviations
    of all such residuals if that is larger. Surfaces move smoothly; a histogram match that landed on a
    look-alike patch does not."""
    out = valid.copy()
    idx = np.nonzero(valid)[0]
    if len(idx) <= k:
        return out
    vec = np.ascontiguousarray(motion_px[idx], dtype=np.float64)
    residual = np.empty(len(idx))
    CK.neighbour_median_residuals(np.ascontiguousarray(start[idx], dtype=np.float64), vec, k, residual)
    limit = max(tolerance_px, 3.0 * 1.4826 * float(np.median(residual)))
    out[idx] = residual <= limit
    return out


def _back_check(ff_a: FlowFrame, cb, start_px: np.ndarray, slots_b: np.ndarray, config: FlowConfig, mode: int,
                W: float) -> np.ndarray:
    """Search back in frame a, on the grid step around each start: the match must lead back to the start."""
    ca = ff_a.cache
    back = np.empty((len(start_px), 2))
    step = config.coarse_step_px
    radius = step * max(1, int(np.ceil(config.fb_tolerance_px / step)))
    _with_room(ca, lambda: HK.match_back(slots_b, cb.store, start_px, radius, step, ca.params, mode, W, ff_a.points,
                                        ff_a.colors, ff_a.fx, ca.slots, ca.store, ca.planes, ca.ok, ca.count, back),
               len(start_px) * (2 * radius // step + 1) ** 2)
    return np.hypot(back[:, 0] - start_px[:, 0], back[:, 1] - start_px[:, 1]) <= config.fb_tolerance_px


def _lightness_u8(ff: FlowFrame) -> np.ndarray:
    return ff.lightness if ff.lightness is not None else np.ascontiguousarray(ff.colors[..., 0])


def _float_planes(ff: FlowFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lightness as float32 and its gradients (prepared once per frame by prepare_frame)."""
    if ff.lightness_f32 is not None:
        return ff.lightness_f32, ff.gradient_x, ff.gradient_y
    light = _lightness_u8(ff).astype(np.float32)
    gx, gy = gradients(light)
    return light, gx, gy


def lk_half_window(ff: FlowFrame, config: FlowConfig, depth_m: float) -> int:
    """Half size of the Lucas-Kanade window: configured, or the HCH radius at that depth (3 to 15 pixels)."""
    if config.lk_half_window_px > 0:
        return config.lk_half_window_px
    return int(np.clip(np.ceil(config.hch.radius_m * ff.fx / depth_m), 3, 15))


def _refine_lk(ff_a: FlowFrame, ff_b: FlowFrame, pixels: np.ndarray, end_uv: np.ndarray, valid: np.ndarray,
               config: FlowConfig, pred_uv: np.ndarray | None, camera: CameraModel, motion: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lucas-Kanade on the lightness plane, started at the HCH match, and back again from where it ends.

    HCH decides which surface point it is (rotation invariant, with shape); Lucas-Kanade locates it to a
    fraction of a pixel, which a histogram cannot. A refinement is trusted when it moved at most
    ``lk_max_shift_px`` from the HCH match and a backward run from where it ended returns within
    ``lk_fb_tolerance_px`` of the start; the backward run knows the predicted motion, not the start or the
    forward match (``lk_back_check``: the same masked tracker, default, or OpenCV's pyramidal one). With
    ``lk_fb_average`` the end is moved back by half the forward-backward error: the two runs' errors averaged.
    ``pred_uv``: the predicted end positions, None when the caller predicted nothing; ``motion``: the predicted
    rigid motion (4x4) the windows follow, None for plain translating windows.
    """
    la, lb = _lightness_u8(ff_a), _lightness_u8(ff_b)
    sel = np.nonzero(valid)[0]
    half = lk_half_window(ff_a, config, float(np.nanmedian(ff_a.points[pixels[sel, 1], pixels[sel, 0], 2])))
    out = np.full_like(end_uv, np.nan)
    ok = np.zeros(len(end_uv), dtype=bool)
    edge = np.zeros(len(end_uv), dtype=bool)
    if config.lk_depth_jump_m > 0:  # windows across a depth edge see two motions at once: not trusted
        jump = np.empty(len(sel))
        HK.depth_range(ff_a.points, pixels[sel, 0], pixels[sel, 1], half, jump)
        edge[sel[jump > config.lk_depth_jump_m]] = True
        sel = sel[jump <= config.lk_depth_jump_m]
    if not len(sel):
        return out, ok, edge
    # Forward: masked, zero-mean Lucas-Kanade from the HCH match (twistcap.flow.lk explains why not OpenCV's).
    template, gx, gy = _float_planes(ff_a)
    image = _float_planes(ff_b)[0]
    refined = np.empty((len(sel), 2))
    status = np.zeros(len(sel), dtype=np.bool_)
    m, k, warp = _window_warp(camera, motion, config)
    surfaces_a = _warp_surfaces(ff_a, pixels[sel], config) if warp else np.full((len(sel), SK.SURFACE_SIZE), np.nan)
    LK.masked_lk(template, gx, gy, image, ff_a.points, pixels[sel].astype(np.int64),
                np.ascontiguousarray(end_uv[sel]), half, config.hch.radius_m, 10, 0.02, config.lk_min_eigenvalue,
                refined, status, _symmetric(ff_a, config), m, k, surfaces_a, warp,
                config.lk_gain)
    p1 = np.where(status[:, None], refined, end_uv[sel])
    if config.lk_back_check == "masked" and pred_uv is not None:
        # The masked tracker started where the predicted motion puts the start: it knows neither the start
        # nor the forward match.
        back, status_back = _masked_back(ff_a, ff_b, p1, p1 - (pred_uv[sel] - pixels[sel]), half, config,
                                         _window_warp(camera, None if motion is None else np.linalg.inv(motion),
                                                      config))
    else:
        back, status_back = _pyramid_back(la, lb, p1)
        if config.lk_back_check == "masked":  # no prediction: refined from where the pyramidal run got to
            back, status_back = _masked_back(ff_a, ff_b, p1, np.where(status_back[:, None], back, np.nan), half,
                                             config, _window_warp(camera, None, config))
    fb = back - pixels[sel]  # the forward-backward error
    moved = np.hypot(*(p1 - end_uv[sel]).T)
    trust = status & status_back & (moved <= config.lk_max_shift_px) & (np.hypot(*fb.T) <= config.lk_fb_tolerance_px)
    if config.lk_fb_average_for(ff_a.stereo_q is not None):
        # The backward run measured the same motion again: its end misses the start by the two runs' errors
        # together, so half of that distance taken off the forward end averages them.
        p1 = p1 - 0.5 * fb
    out[sel[trust]] = p1[trust]
    ok[sel[trust]] = True
    return out, ok, edge


def _symmetric(ff: FlowFrame, config: FlowConfig) -> bool:
    """Whether Lucas-Kanade windows are masked symmetrically (``FlowConfig.lk_mask_for`` the frame's sensor)."""
    return config.lk_mask_for(ff.stereo_q is not None) == "symmetric"


def _window_warp(camera: CameraModel, motion: np.ndarray | None, config: FlowConfig) -> tuple:
    """The (motion, intrinsics, warp) arguments of ``_kernels.masked_lk``."""
    warp = motion is not None and config.lk_warp
    m = np.ascontiguousarray(motion, dtype=np.float64) if warp else np.eye(4)
    return m, np.array([camera.fx, camera.fy, camera.cx, camera.cy]), warp


def _masked_back(ff_a: FlowFrame, ff_b: FlowFrame, ends: np.ndarray, initial: np.ndarray, half: int,
                 config: FlowConfig, warp: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Backward run with the forward run's own tracker (masked to the end's surface, zero-mean): from the
    whole pixel nearest each end back to frame a, started at ``initial``. Returns (positions in frame a of the
    ends, converged). Measured: OpenCV's unmasked pyramidal run alone drifts at a fast-turning limb's flanks
    (median forward-backward distance 0.6-0.7 px at 12-15 deg/frame against 0.25 at rest), so half the good
    flows were dropped there."""
    template, gx, gy = _float_planes(ff_b)
    image = _float_planes(ff_a)[0]
    anchor = np.rint(ends)
    H, W = template.shape
    inside = (anchor[:, 0] >= 0) & (anchor[:, 0] < W) & (anchor[:, 1] >= 0) & (anchor[:, 1] < H)
    anchor = np.where(inside[:, None], anchor, 0.0)
    known = np.isfinite(initial).all(axis=1)
    start = np.where(known[:, None], initial + (anchor - ends), anchor)  # for the whole-pixel window
    back = np.empty((len(ends), 2))
    ok = np.zeros(len(ends), dtype=np.bool_)
    m, k, use = warp
    a = anchor.astype(np.int64)
    surfaces_b = _warp_surfaces(ff_b, a, config) if use else np.full((len(ends), SK.SURFACE_SIZE), np.nan)
    LK.masked_lk(template, gx, gy, image, ff_b.points, anchor.astype(np.int64), np.ascontiguousarray(start), half,
                config.hch.radius_m, 10, 0.02, config.lk_min_eigenvalue, back, ok, _symmetric(ff_a, config), m, k,
                surfaces_b, use, config.lk_gain)
    # The anchor is the end rounded: carry its sub-pixel remainder back over.
    return back + (ends - anchor), ok & inside & known


def _pyramid_back(la: np.ndarray, lb: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Backward run with OpenCV's pyramidal Lucas-Kanade from where the forward run ended, with no knowledge of
    the start or the motion (pyramidal, so that it can travel the whole displacement). Returns (positions in
    frame a, converged)."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01)
    p1 = ends.astype(np.float32).reshape(-1, 1, 2)
    back, status, _ = cv2.calcOpticalFlowPyrLK(lb, la, p1.copy(), None, winSize=(9, 9), maxLevel=2,
                                               criteria=criteria)
    return back.reshape(-1, 2).astype(np.float64), status.ravel() == 1
