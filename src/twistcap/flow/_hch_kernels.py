"""numba kernels of the HCH descriptor and its matching, twins of the NumPy reference in :mod:`twistcap.flow.hch`.

``describe`` computes one descriptor exactly as :func:`twistcap.flow.hch.hch_descriptors` does (checked by
tests/test_flow.py); ``match`` and ``match_back`` search candidates with a per-frame descriptor cache so that a
pixel is described once per frame however many searches visit it; ``depth_range`` gives the depth span of a
window, which the refinement uses.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._numba import FASTMATH as _FAST
from .._numba import add_moments3

# params layout (float64 array): see pack_params
P_RADIUS, P_RINGS, P_HB, P_HR, P_LB, P_LR, P_CB, P_CR, P_HW, P_MODE, P_MIN, P_DIST = range(12)


@njit(cache=True, nogil=True, fastmath=_FAST, inline="always")
def _soft(x, lo, hi, bins, circular):
    pos = (x - lo) / (hi - lo) * bins - 0.5
    if circular:
        f = math.floor(pos)
        w1 = pos - f
        i0 = int(f) % bins
        return i0, (i0 + 1) % bins, 1.0 - w1, w1
    if pos < 0.0:
        pos = 0.0
    elif pos > bins - 1.0:
        pos = bins - 1.0
    i0 = int(math.floor(pos))
    if i0 > bins - 1:
        i0 = bins - 1
    w1 = pos - i0
    i1 = i0 + 1 if i0 + 1 < bins else bins - 1
    return i0, i1, 1.0 - w1, w1


@njit(cache=True, nogil=True)
def smallest_eigenvector(a00, a01, a02, a11, a12, a22):
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix (closed form, Smith 1961)."""
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = math.sqrt(p2 / 6.0)
    out = np.empty(3)
    if p < 1e-30:
        out[0], out[1], out[2] = 0.0, 0.0, 1.0
        return out
    b00, b11, b22 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p
    b01, b02, b12 = a01 / p, a02 / p, a12 / p
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    r = min(1.0, max(-1.0, r))
    phi = math.acos(r) / 3.0
    lam = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    r0 = (a00 - lam, a01, a02)
    r1 = (a01, a11 - lam, a12)
    r2 = (a02, a12, a22 - lam)
    best = -1.0
    for k in range(3):
        if k == 0:
            x, y = r0, r1
        elif k == 1:
            x, y = r0, r2
        else:
            x, y = r1, r2
        cx = x[1] * y[2] - x[2] * y[1]
        cy = x[2] * y[0] - x[0] * y[2]
        cz = x[0] * y[1] - x[1] * y[0]
        n = cx * cx + cy * cy + cz * cz
        if n > best:
            best = n
            out[0], out[1], out[2] = cx, cy, cz
    n = math.sqrt(best)
    if n < 1e-300:
        out[0], out[1], out[2] = 0.0, 0.0, 1.0
        return out
    out /= n
    return out


@njit(cache=True, nogil=True, inline="always")
def _neighbours(points, u, v, radius, fx, step=1):
    """The valid neighbours q of pixel p = (u, v) within ``radius`` metres: rows (ex, ey, ez, |e|^2, y, x) of the
    offsets e = q - p (offsets, so that the moments keep their precision) and their count. The pixel window is
    the radius seen at p's depth, taken every ``step`` pixels in both directions (p's row and column included);
    the count is 0 where p has no depth."""
    H, W = points.shape[0], points.shape[1]
    px, py, pz = points[v, u, 0], points[v, u, 1], points[v, u, 2]
    if not pz > 0:
        return np.empty((0, 6)), 0
    rho = radius * fx / pz
    half = int(math.ceil(rho))
    r2 = radius * radius
    rho2 = rho * rho
    side = 2 * (half // step) + 1
    buf = np.empty((side * side, 6))
    n = 0
    for dy in range(-(half // step) * step, half + 1, step):
        y = v + dy
        if y < 0 or y >= H:
            continue
        for dx in range(-(half // step) * step, half + 1, step):
            x = u + dx
            if x < 0 or x >= W:
                continue
            if dx * dx + dy * dy > rho2:
                continue
            ex = points[y, x, 0] - px
            ey = points[y, x, 1] - py
            ez = points[y, x, 2] - pz
            d2 = ex * ex + ey * ey + ez * ez
            if not d2 <= r2:
                continue
            buf[n, 0], buf[n, 1], buf[n, 2], buf[n, 3], buf[n, 4], buf[n, 5] = ex, ey, ez, d2, y, x
            n += 1
    return buf, n


@njit(cache=True, nogil=True, inline="always")  # compiled with its caller's fast-math flags
def _plane(buf, n, px, py, pz):
    """Mean offset, centroid and camera-facing unit normal of the first n neighbours from ``_neighbours``."""
    m = (0.0,) * 9
    for k in range(n):
        m = add_moments3(m, buf[k, 0], buf[k, 1], buf[k, 2])
    sx, sy, sz, sxx, sxy, sxz, syy, syz, szz = m
    mx, my, mz = sx / n, sy / n, sz / n
    nv = smallest_eigenvector(sxx / n - mx * mx, sxy / n - mx * my, sxz / n - mx * mz, syy / n - my * my,
                              syz / n - my * mz, szz / n - mz * mz)
    cx, cy, cz = px + mx, py + my, pz + mz
    if nv[0] * cx + nv[1] * cy + nv[2] * cz > 0:
        nv = -nv
    return mx, my, mz, cx, cy, cz, nv


@njit(cache=True, nogil=True, fastmath=_FAST)
def describe(points, colors, fx, u, v, params, desc, plane):
    """Descriptor of pixel (u, v) into ``desc`` (D,) and ``plane`` (6,); returns False when invalid.

    The neighbours' plane gives each one its height; a pass over them bins height, lightness and chroma per
    ring of distance.
    """
    radius = params[P_RADIUS]
    rings = int(params[P_RINGS])
    hb, lb, cb = int(params[P_HB]), int(params[P_LB]), int(params[P_CB])
    hr, lr, cr, hw = params[P_HR], params[P_LR], params[P_CR], params[P_HW]
    hsv = params[P_MODE] > 0.5
    min_points = int(params[P_MIN])
    per_ring = hb + lb + 2 * cb
    desc[:] = 0.0
    plane[:] = np.nan
    buf, n = _neighbours(points, u, v, radius, fx)
    if n < min_points or n == 0:
        return False
    r2 = radius * radius
    mx, my, mz, cx, cy, cz, nv = _plane(buf, n, points[v, u, 0], points[v, u, 1], points[v, u, 2])
    sl = 0.0
    for k in range(n):
        sl += colors[int(buf[k, 4]), int(buf[k, 5]), 0]
    mean_l = max(sl / n, 1e-6)
    counts = np.zeros(4)
    for k in range(n):
        ring = int(rings * buf[k, 3] / r2)
        if ring > rings - 1:
            ring = rings - 1
        counts[ring] += 1.0
        base = ring * per_ring
        h = nv[0] * (buf[k, 0] - mx) + nv[1] * (buf[k, 1] - my) + nv[2] * (buf[k, 2] - mz)
        i0, i1, w0, w1 = _soft(h, -hr, hr, hb, False)
        desc[base + i0] += w0
        desc[base + i1] += w1
        base += hb
        y, x = int(buf[k, 4]), int(buf[k, 5])
        i0, i1, w0, w1 = _soft(colors[y, x, 0] / mean_l, 1.0 - lr, 1.0 + lr, lb, False)
        desc[base + i0] += w0
        desc[base + i1] += w1
        base += lb
        if hsv:
            i0, i1, w0, w1 = _soft(colors[y, x, 1], 0.0, 180.0, cb, True)
        else:
            i0, i1, w0, w1 = _soft(colors[y, x, 1], 128.0 - cr, 128.0 + cr, cb, False)
        desc[base + i0] += w0
        desc[base + i1] += w1
        base += cb
        if hsv:
            i0, i1, w0, w1 = _soft(colors[y, x, 2], 0.0, 4.0 * cr, cb, False)
        else:
            i0, i1, w0, w1 = _soft(colors[y, x, 2], 128.0 - cr, 128.0 + cr, cb, False)
        desc[base + i0] += w0
        desc[base + i1] += w1
    for j in range(rings):
        norm = 1.0 / max(counts[j], 1.0)
        base = j * per_ring
        for k in range(per_ring):
            desc[base + k] *= (hw if k < hb else 1.0) * norm
    plane[0], plane[1], plane[2] = cx, cy, cz
    plane[3], plane[4], plane[5] = nv[0], nv[1], nv[2]
    return True


@njit(cache=True, nogil=True)
def distance(a, b, mode, total):
    """0: chi-square, 1: intersection, 2: Bhattacharyya (Hellinger form); normalised to [0, 1]."""
    s = 0.0
    if mode == 0:
        for k in range(len(a)):
            t = a[k] + b[k]
            if t > 0:
                s += (a[k] - b[k]) ** 2 / t
        return 0.5 * s / total
    if mode == 1:
        for k in range(len(a)):
            s += min(a[k], b[k])
        return 1.0 - s / total
    for k in range(len(a)):
        s += math.sqrt(a[k] * b[k])
    return math.sqrt(max(0.0, 1.0 - s / total))


@njit(cache=True, nogil=True)
def cached(points, colors, fx, u, v, params, slots, store, planes, ok, count):
    """Slot of pixel (u, v) in the frame's descriptor cache (computed on first use); -1 when full. ``slots``
    holds slot + 1 (0: not described yet), so that a frame's map starts as calloc'd zeros."""
    s = slots[v, u] - 1
    if s >= 0:
        return s
    s = count[0]
    if s >= store.shape[0]:
        return -1
    ok[s] = describe(points, colors, fx, u, v, params, store[s], planes[s])
    slots[v, u] = s + 1
    count[0] = s + 1
    return s


@njit(cache=True, nogil=True)
def describe_many(points, colors, fx, us, vs, params, slots, store, planes, ok, count, out):
    for i in range(len(us)):
        out[i] = cached(points, colors, fx, us[i], vs[i], params, slots, store, planes, ok, count)


@njit(cache=True, nogil=True)
def _distance_at(desc, u, v, mode, total, points, colors, fx, params, slots, store, planes, ok, count):
    """Distance from ``desc`` to the descriptor of pixel (u, v) (described on first use); inf off the image,
    where the pixel has no valid descriptor or the cache is full."""
    if u < 0 or u >= points.shape[1] or v < 0 or v >= points.shape[0]:
        return np.inf
    s = cached(points, colors, fx, u, v, params, slots, store, planes, ok, count)
    if s < 0 or not ok[s]:
        return np.inf
    return distance(desc, store[s], mode, total)


@njit(cache=True, nogil=True)
def _parabola(dm, d0, dp):
    den = dm - 2.0 * d0 + dp
    if den <= 1e-12:
        return 0.0
    off = 0.5 * (dm - dp) / den
    return min(0.5, max(-0.5, off))


@njit(cache=True, nogil=True)
def match(desc_a, pred_uv, pred_xyz, radius_px, gate_m, step, climb, refine, params, mode, total,
          points, colors, fx, slots, store, planes, ok, count, out_uv, out_d1, out_d2, out_slot):
    """For each start descriptor: best candidate in frame b around its prediction, the best distance and the
    best distance outside its neighbourhood.

    Candidates lie on a grid of ``step`` pixels anchored at the image origin, so that the searches of
    neighbouring markers share (cached) candidates; ``climb`` rounds of one-pixel hill climbing and, with
    ``refine``, a parabola through the four neighbours follow."""
    H, W = points.shape[0], points.shape[1]
    gate2 = gate_m * gate_m
    for i in range(desc_a.shape[0]):
        out_slot[i] = -1
        out_d1[i] = np.inf
        out_d2[i] = np.inf
        out_uv[i, 0] = np.nan
        out_uv[i, 1] = np.nan
        pu, pv, R = pred_uv[i, 0], pred_uv[i, 1], radius_px[i]
        if not (R > 0 and pu == pu):
            continue
        cu, cv = step * int(round(pu / step)), step * int(round(pv / step))
        r = int(math.ceil(R))
        best, bu, bv = np.inf, -1, -1
        # coarse pass: remember candidates to find the runner-up later
        nc = 0
        cand_d = np.empty((2 * r // step + 3) ** 2)
        cand_u = np.empty((2 * r // step + 3) ** 2, dtype=np.int64)
        cand_v = np.empty((2 * r // step + 3) ** 2, dtype=np.int64)
        for dv in range(-r, r + 1, step):
            for du in range(-r, r + 1, step):
                u, v = cu + du, cv + dv
                if (u - pu) ** 2 + (v - pv) ** 2 > R * R:
                    continue
                if u < 0 or u >= W or v < 0 or v >= H:
                    continue
                gx = points[v, u, 0] - pred_xyz[i, 0]
                gy = points[v, u, 1] - pred_xyz[i, 1]
                gz = points[v, u, 2] - pred_xyz[i, 2]
                if not gx * gx + gy * gy + gz * gz <= gate2:
                    continue
                d = _distance_at(desc_a[i], u, v, mode, total,
                                 points, colors, fx, params, slots, store, planes, ok, count)
                if d == np.inf:
                    continue
                cand_d[nc], cand_u[nc], cand_v[nc] = d, u, v
                nc += 1
                if d < best:
                    best, bu, bv = d, u, v
        if bu < 0:
            continue
        # hill climb at one-pixel steps
        for _ in range(climb):
            moved = False
            nbest, nu, nv = best, bu, bv
            for dv in range(-1, 2):
                for du in range(-1, 2):
                    if du == 0 and dv == 0:
                        continue
                    d = _distance_at(desc_a[i], bu + du, bv + dv, mode, total,
                                     points, colors, fx, params, slots, store, planes, ok, count)
                    if d < nbest:
                        nbest, nu, nv, moved = d, bu + du, bv + dv, True
            if not moved:
                break
            best, bu, bv = nbest, nu, nv
        # runner-up: best coarse candidate away from the winner
        second = np.inf
        for k in range(nc):
            if (cand_u[k] - bu) ** 2 + (cand_v[k] - bv) ** 2 > 2 * step * step and cand_d[k] < second:
                second = cand_d[k]
        fu, fv = float(bu), float(bv)
        if refine:
            dn = np.empty(4)
            good = True
            for k in range(4):
                u = bu + (-1 if k == 0 else 1 if k == 1 else 0)
                v = bv + (-1 if k == 2 else 1 if k == 3 else 0)
                dn[k] = _distance_at(desc_a[i], u, v, mode, total,
                                     points, colors, fx, params, slots, store, planes, ok, count)
                if dn[k] == np.inf:
                    good = False
                    break
            if good:
                fu += _parabola(dn[0], best, dn[1])
                fv += _parabola(dn[2], best, dn[3])
        out_uv[i, 0], out_uv[i, 1] = fu, fv
        out_d1[i], out_d2[i] = best, second
        out_slot[i] = slots[bv, bu] - 1


@njit(cache=True, nogil=True)
def match_back(desc_b_slots, store_b, start_uv, radius, step, params, mode, total,
               points, colors, fx, slots, store, planes, ok, count, out_uv):
    """Backward search in frame a, on a grid of ``step`` pixels centred on each start pixel, for the matched
    descriptor of frame b; ``out_uv`` is where it lands."""
    for i in range(len(desc_b_slots)):
        out_uv[i, 0] = np.nan
        out_uv[i, 1] = np.nan
        sb = desc_b_slots[i]
        if sb < 0:
            continue
        best, bu, bv = np.inf, -1, -1
        for dv in range(-radius, radius + 1, step):
            for du in range(-radius, radius + 1, step):
                u, v = start_uv[i, 0] + du, start_uv[i, 1] + dv
                d = _distance_at(store_b[sb], u, v, mode, total,
                                 points, colors, fx, params, slots, store, planes, ok, count)
                if d < best:
                    best, bu, bv = d, u, v
        if bu >= 0:
            out_uv[i, 0], out_uv[i, 1] = bu, bv


@njit(cache=True, nogil=True)
def depth_range(points, us, vs, half, out):
    """Largest minus smallest valid depth in the (2 half + 1)^2 window around each pixel (0 if none):
    Lucas-Kanade windows that straddle a depth edge see two motions at once."""
    H, W = points.shape[0], points.shape[1]
    for i in range(len(us)):
        lo, hi = np.inf, -np.inf
        for y in range(max(vs[i] - half, 0), min(vs[i] + half + 1, H)):
            for x in range(max(us[i] - half, 0), min(us[i] + half + 1, W)):
                z = points[y, x, 2]
                if z == z:
                    lo = min(lo, z)
                    hi = max(hi, z)
        out[i] = hi - lo if hi >= lo else 0.0


def pack_params(config) -> np.ndarray:
    mode = {"chi2": 0, "intersection": 1, "bhattacharyya": 2}[config.distance]
    return np.array([config.radius_m, config.rings, config.height_bins, config.height_range_m,
                     config.lightness_bins, config.lightness_range, config.chroma_bins, config.chroma_range,
                     config.height_weight, 1.0 if config.color_space == "hsv" else 0.0, config.min_points, mode],
                    dtype=np.float64)
