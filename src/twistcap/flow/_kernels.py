"""numba kernels of the HCH hot path, twins of the NumPy reference in :mod:`twistcap.flow.hch`.

``describe`` computes one descriptor exactly as :func:`twistcap.flow.hch.hch_descriptors` does (checked by
tests/test_flow_kernels.py); ``match`` and ``match_back`` search candidates with a per-frame descriptor
cache so that a pixel is described once per frame however many searches visit it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Fast-math without the no-NaN / no-inf assumptions: the kernels test for NaN (invalid depth).
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}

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


@njit(cache=True, nogil=True)
def _plane(n, sx, sy, sz, sxx, sxy, sxz, syy, syz, szz, px, py, pz):
    """Centroid and camera-facing unit normal from the sums of n offsets e = q - p and their products."""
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

    One scan of the pixel window collects the neighbours (offsets from p, so the moments keep their
    precision) and their first and second moments; a second pass over the collected neighbours bins them.
    """
    H, W = points.shape[0], points.shape[1]
    radius = params[P_RADIUS]
    rings = int(params[P_RINGS])
    hb, lb, cb = int(params[P_HB]), int(params[P_LB]), int(params[P_CB])
    hr, lr, cr, hw = params[P_HR], params[P_LR], params[P_CR], params[P_HW]
    hsv = params[P_MODE] > 0.5
    min_points = int(params[P_MIN])
    per_ring = hb + lb + 2 * cb
    desc[:] = 0.0
    plane[:] = np.nan
    px, py, pz = points[v, u, 0], points[v, u, 1], points[v, u, 2]
    if not pz > 0:
        return False
    rho = radius * fx / pz
    half = int(math.ceil(rho))
    r2 = radius * radius
    rho2 = rho * rho
    side = 2 * half + 1
    buf = np.empty((side * side, 7))  # ex, ey, ez, d2, light, chroma1, chroma2
    n = 0
    sx = sy = sz = sl = 0.0
    sxx = sxy = sxz = syy = syz = szz = 0.0
    y0, y1 = max(v - half, 0), min(v + half + 1, H)
    x0, x1 = max(u - half, 0), min(u + half + 1, W)
    for y in range(y0, y1):
        dy = y - v
        for x in range(x0, x1):
            dx = x - u
            if dx * dx + dy * dy > rho2:
                continue
            ex = points[y, x, 0] - px
            ey = points[y, x, 1] - py
            ez = points[y, x, 2] - pz
            d2 = ex * ex + ey * ey + ez * ez
            if not d2 <= r2:
                continue
            buf[n, 0], buf[n, 1], buf[n, 2], buf[n, 3] = ex, ey, ez, d2
            buf[n, 4], buf[n, 5], buf[n, 6] = colors[y, x, 0], colors[y, x, 1], colors[y, x, 2]
            n += 1
            sx += ex
            sy += ey
            sz += ez
            sl += colors[y, x, 0]
            sxx += ex * ex
            sxy += ex * ey
            sxz += ex * ez
            syy += ey * ey
            syz += ey * ez
            szz += ez * ez
    if n < min_points:
        return False
    mx, my, mz, cx, cy, cz, nv = _plane(n, sx, sy, sz, sxx, sxy, sxz, syy, syz, szz, px, py, pz)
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
        i0, i1, w0, w1 = _soft(buf[k, 4] / mean_l, 1.0 - lr, 1.0 + lr, lb, False)
        desc[base + i0] += w0
        desc[base + i1] += w1
        base += lb
        if hsv:
            i0, i1, w0, w1 = _soft(buf[k, 5], 0.0, 180.0, cb, True)
        else:
            i0, i1, w0, w1 = _soft(buf[k, 5], 128.0 - cr, 128.0 + cr, cb, False)
        desc[base + i0] += w0
        desc[base + i1] += w1
        base += cb
        if hsv:
            i0, i1, w0, w1 = _soft(buf[k, 6], 0.0, 4.0 * cr, cb, False)
        else:
            i0, i1, w0, w1 = _soft(buf[k, 6], 128.0 - cr, 128.0 + cr, cb, False)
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
    """Slot of pixel (u, v) in the frame's descriptor cache (computed on first use); -1 when full."""
    s = slots[v, u]
    if s >= 0:
        return s
    s = count[0]
    if s >= store.shape[0]:
        return -1
    ok[s] = describe(points, colors, fx, u, v, params, store[s], planes[s])
    slots[v, u] = s
    count[0] = s + 1
    return s


@njit(cache=True, nogil=True)
def describe_many(points, colors, fx, us, vs, params, slots, store, planes, ok, count, out):
    for i in range(len(us)):
        out[i] = cached(points, colors, fx, us[i], vs[i], params, slots, store, planes, ok, count)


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
                s = cached(points, colors, fx, u, v, params, slots, store, planes, ok, count)
                if s < 0 or not ok[s]:
                    continue
                d = distance(desc_a[i], store[s], mode, total)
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
                    u, v = bu + du, bv + dv
                    if (du == 0 and dv == 0) or u < 0 or u >= W or v < 0 or v >= H:
                        continue
                    s = cached(points, colors, fx, u, v, params, slots, store, planes, ok, count)
                    if s < 0 or not ok[s]:
                        continue
                    d = distance(desc_a[i], store[s], mode, total)
                    if d < nbest:
                        nbest, nu, nv, moved = d, u, v, True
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
                if u < 0 or u >= W or v < 0 or v >= H:
                    good = False
                    break
                s = cached(points, colors, fx, u, v, params, slots, store, planes, ok, count)
                if s < 0 or not ok[s]:
                    good = False
                    break
                dn[k] = distance(desc_a[i], store[s], mode, total)
            if good:
                fu += _parabola(dn[0], best, dn[1])
                fv += _parabola(dn[2], best, dn[3])
        out_uv[i, 0], out_uv[i, 1] = fu, fv
        out_d1[i], out_d2[i] = best, second
        out_slot[i] = slots[bv, bu]


@njit(cache=True, nogil=True)
def match_back(desc_b_slots, store_b, start_uv, radius, step, params, mode, total,
               points, colors, fx, slots, store, planes, ok, count, out_uv):
    """Backward search in frame a, on a grid of ``step`` pixels centred on each start pixel, for the matched
    descriptor of frame b; ``out_uv`` is where it lands."""
    H, W = points.shape[0], points.shape[1]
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
                if u < 0 or u >= W or v < 0 or v >= H:
                    continue
                s = cached(points, colors, fx, u, v, params, slots, store, planes, ok, count)
                if s < 0 or not ok[s]:
                    continue
                d = distance(store_b[sb], store[s], mode, total)
                if d < best:
                    best, bu, bv = d, u, v
        if bu >= 0:
            out_uv[i, 0], out_uv[i, 1] = bu, bv


@njit(cache=True, nogil=True)
def fit_planes(points, fx, us, vs, radius, min_points, out):
    """Plane (centroid, normal towards the camera) of N(p) at integer pixels: the geometry half of
    ``describe``, for end points refined below the pixel grid."""
    H, W = points.shape[0], points.shape[1]
    for i in range(len(us)):
        u, v = us[i], vs[i]
        out[i, :] = np.nan
        if u < 0 or u >= W or v < 0 or v >= H:
            continue
        px, py, pz = points[v, u, 0], points[v, u, 1], points[v, u, 2]
        if not pz > 0:
            continue
        rho = radius * fx / pz
        half = int(math.ceil(rho))
        n = 0
        sx = sy = sz = sxx = sxy = sxz = syy = syz = szz = 0.0
        for y in range(max(v - half, 0), min(v + half + 1, H)):
            dy = y - v
            for x in range(max(u - half, 0), min(u + half + 1, W)):
                dx = x - u
                if dx * dx + dy * dy > rho * rho:
                    continue
                ex, ey, ez = points[y, x, 0] - px, points[y, x, 1] - py, points[y, x, 2] - pz
                if not ex * ex + ey * ey + ez * ez <= radius * radius:
                    continue
                n += 1
                sx += ex
                sy += ey
                sz += ez
                sxx += ex * ex
                sxy += ex * ey
                sxz += ex * ez
                syy += ey * ey
                syz += ey * ez
                szz += ez * ez
        if n < min_points:
            continue
        _, _, _, cx, cy, cz, nv = _plane(n, sx, sy, sz, sxx, sxy, sxz, syy, syz, szz, px, py, pz)
        out[i, 0], out[i, 1], out[i, 2] = cx, cy, cz
        out[i, 3], out[i, 4], out[i, 5] = nv[0], nv[1], nv[2]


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


@njit(cache=True, nogil=True, fastmath=_FAST)
def _clamp(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@njit(cache=True, nogil=True, fastmath=_FAST)
def _bilinear_at(img, x, y):
    H, W = img.shape[0], img.shape[1]
    x, y = _clamp(x, 0.0, W - 1.001), _clamp(y, 0.0, H - 1.001)
    x0, y0 = int(x), int(y)
    fx, fy = x - x0, y - y0
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy) + img[y0 + 1, x0] * (1 - fx) * fy
            + img[y0 + 1, x0 + 1] * fx * fy)


@njit(cache=True, nogil=True, fastmath=_FAST)
def _keys(t):
    """Keys' cubic convolution kernel (a = -0.5) at |t| <= 2."""
    t = abs(t)
    if t < 1.0:
        return (1.5 * t - 2.5) * t * t + 1.0
    if t < 2.0:
        return ((-0.5 * t + 2.5) * t - 4.0) * t + 2.0
    return 0.0


@njit(cache=True, nogil=True, fastmath=_FAST)
def _cubic_row_at(img, x, y):
    """Cubic (Keys) along the row, linear across rows. Bilinear interpolation blurs by an amount that depends
    on the fractional position, so a window at a sub-pixel x sees a softer image than one on whole pixels;
    along the rows that turns up as disparity. Across the rows both stereo images are sampled at the same
    fractional y, so linear is enough there (and half the cost)."""
    H, W = img.shape[0], img.shape[1]
    x, y = _clamp(x, 1.0, W - 2.001), _clamp(y, 0.0, H - 1.001)
    x0, y0 = int(x), int(y)
    fx, fy = x - x0, y - y0
    w0, w1, w2, w3 = _keys(fx + 1.0), _keys(fx), _keys(1.0 - fx), _keys(2.0 - fx)
    r0 = img[y0, x0 - 1] * w0 + img[y0, x0] * w1 + img[y0, x0 + 1] * w2 + img[y0, x0 + 2] * w3
    r1 = img[y0 + 1, x0 - 1] * w0 + img[y0 + 1, x0] * w1 + img[y0 + 1, x0 + 1] * w2 + img[y0 + 1, x0 + 2] * w3
    return r0 * (1.0 - fy) + r1 * fy


@njit(cache=True, nogil=True, fastmath=_FAST, inline="always")
def _same_surface(points, y, x, px, py, pz, radius):
    """Pixel (x, y) is inside the image and its point within ``radius`` (3D) of (px, py, pz)."""
    if y < 0 or y >= points.shape[0] or x < 0 or x >= points.shape[1]:
        return False
    ex, ey, ez = points[y, x, 0] - px, points[y, x, 1] - py, points[y, x, 2] - pz
    return ex * ex + ey * ey + ez * ez <= radius * radius


@njit(cache=True, nogil=True, fastmath=_FAST, inline="always")
def _predicted_px(plane, y, x, motion, k):
    """Where the point seen at pixel (x, y) on ``plane`` (centroid, unit normal) projects after the rigid ``motion``
    (4x4): (u, v), NaN if unknown."""
    rx, ry = (x - k[2]) / k[0], (y - k[3]) / k[1]
    den = plane[3] * rx + plane[4] * ry + plane[5]
    if not abs(den) > 1e-9:
        return np.nan, np.nan
    depth = (plane[0] * plane[3] + plane[1] * plane[4] + plane[2] * plane[5]) / den
    px, py, pz = rx * depth, ry * depth, depth
    X = motion[0, 0] * px + motion[0, 1] * py + motion[0, 2] * pz + motion[0, 3]
    Y = motion[1, 0] * px + motion[1, 1] * py + motion[1, 2] * pz + motion[1, 3]
    Z = motion[2, 0] * px + motion[2, 1] * py + motion[2, 2] * pz + motion[2, 3]
    if not Z > 0:
        return np.nan, np.nan
    return k[0] * X / Z + k[2], k[1] * Y / Z + k[3]


@njit(cache=True, nogil=True, fastmath=_FAST)
def _solve_spd4(M, r, out, L, y):
    """Solve the symmetric positive (semi)definite 4x4 system M out = r, upper triangle of M filled (Cholesky,
    with a tiny ridge; ``L`` (4, 4) and ``y`` (4,) are scratch): np.linalg.solve costs more than the window's
    whole fit."""
    for i in range(4):
        for j in range(i + 1):
            acc = M[j, i] if j <= i else M[i, j]
            if i == j:
                acc += 1e-9 * (1.0 + M[i, i])
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(acc) if acc > 0 else 1e-12
            else:
                L[i, j] = acc / L[j, j]
    for i in range(4):
        acc = r[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    for i in range(3, -1, -1):
        acc = y[i]
        for k in range(i + 1, 4):
            acc -= L[k, i] * out[k]
        out[i] = acc / L[i, i]


@njit(cache=True, nogil=True, fastmath=_FAST)
def masked_lk(T, gx, gy, I, points_a, starts, initial, half, radius, iterations, eps, min_eigenvalue, out, ok,
              symmetric, motion, intrinsics, planes, warp, gain):
    """Twin of :func:`twistcap.flow.lk.masked_lk_reference` (``gx``, ``gy`` from its ``gradients``).

    ``warp``: each window pixel is sampled where the predicted rigid ``motion`` (4x4, camera frame) moves it
    relative to the centre, so that the translation solved for is the centre's even where the motion varies across
    the window (a turning limb). The window's surface is the plane of its neighbourhood (``planes`` (M, 6):
    centroid, unit normal; pixels are lifted onto it along their rays with ``intrinsics`` fx, fy, cx, cy, and
    moved points projected the same way): raw depths' noise, times the rotation, would move the pixels around.
    ``gain``: the sampled window is compared under a gain that varies linearly across it, and an offset, fitted
    each iteration (a shading that changes as the surface turns through it; a uniform gain is not enough where
    the shading's gradient is as strong as a faint print's)."""
    H, W = T.shape[0], T.shape[1]
    n_max = (2 * half + 1) ** 2
    t = np.empty(n_max)
    g0 = np.empty(n_max)
    g1 = np.empty(n_max)
    ddx = np.empty(n_max)
    ddy = np.empty(n_max)
    s_vals = np.empty(n_max)
    M = np.zeros((4, 4))
    r4 = np.zeros(4)
    coef = np.zeros(4)
    Lc = np.zeros((4, 4))
    yc = np.zeros(4)
    for i in range(starts.shape[0]):
        ok[i] = False
        out[i, 0] = np.nan
        out[i, 1] = np.nan
        u, v = starts[i, 0], starts[i, 1]
        cx, cy = initial[i, 0], initial[i, 1]
        if not (cx == cx and cy == cy):
            continue
        px0, py0, pz0 = points_a[v, u, 0], points_a[v, u, 1], points_a[v, u, 2]
        cu = cv = 0.0
        if warp:
            cu, cv = _predicted_px(planes[i], v, u, motion, intrinsics)
            if not (cu == cu and cv == cv):
                continue
        n = 0
        for dyi in range(-half, half + 1):
            y = v + dyi
            if y < 0 or y >= H:
                continue
            for dxi in range(-half, half + 1):
                x = u + dxi
                if x < 0 or x >= W:
                    continue
                if not _same_surface(points_a, y, x, px0, py0, pz0, radius):
                    continue
                if symmetric and not _same_surface(points_a, v - dyi, u - dxi, px0, py0, pz0, radius):
                    continue  # its mirror image through the centre must be on the surface too
                ox, oy = float(dxi), float(dyi)
                if warp:
                    wu, wv = _predicted_px(planes[i], y, x, motion, intrinsics)
                    if not (wu == wu and wv == wv):
                        continue
                    ox, oy = wu - cu, wv - cv
                t[n] = T[y, x]
                g0[n] = gx[y, x]
                g1[n] = gy[y, x]
                ddx[n] = ox
                ddy[n] = oy
                n += 1
        if n < 12:
            continue
        tm = g0m = g1m = 0.0
        for k in range(n):
            tm += t[k]
            g0m += g0[k]
            g1m += g1[k]
        tm /= n
        g0m /= n
        g1m /= n
        a00 = a01 = a11 = tt = 0.0
        for k in range(n):
            t[k] -= tm
            g0[k] -= g0m
            g1[k] -= g1m
            a00 += g0[k] * g0[k]
            a01 += g0[k] * g1[k]
            a11 += g1[k] * g1[k]
            tt += t[k] * t[k]
        tr = (a00 + a11) / n
        det = a00 * a11 - a01 * a01
        lam_min = 0.5 * tr - math.sqrt(max(0.25 * tr * tr - det / (n * n), 0.0))
        if lam_min < min_eigenvalue or det <= 0:
            continue
        i00, i01, i11 = a11 / det, -a01 / det, a00 / det
        for _ in range(iterations):
            sm = 0.0
            for k in range(n):
                s_vals[k] = _bilinear_at(I, cx + ddx[k], cy + ddy[k])
                sm += s_vals[k]
            sm /= n
            if gain:
                # Photometric model: the template is the sampled window times a gain that varies linearly across
                # the window, plus an offset (least squares on [s, s x, s y, 1], offsets scaled by the half size).
                m00 = m01 = m02 = m03 = m11 = m12 = m13 = m22 = m23 = m33 = 0.0
                q0 = q1 = q2 = q3 = 0.0
                for k in range(n):
                    c0 = s_vals[k]
                    c1 = c0 * ddx[k] / half
                    c2 = c0 * ddy[k] / half
                    m00 += c0 * c0
                    m01 += c0 * c1
                    m02 += c0 * c2
                    m03 += c0
                    m11 += c1 * c1
                    m12 += c1 * c2
                    m13 += c1
                    m22 += c2 * c2
                    m23 += c2
                    q0 += c0 * t[k]
                    q1 += c1 * t[k]
                    q2 += c2 * t[k]
                    q3 += t[k]
                M[0, 0], M[0, 1], M[0, 2], M[0, 3] = m00, m01, m02, m03
                M[1, 1], M[1, 2], M[1, 3] = m11, m12, m13
                M[2, 2], M[2, 3], M[3, 3] = m22, m23, float(n)
                r4[0], r4[1], r4[2], r4[3] = q0, q1, q2, q3
                _solve_spd4(M, r4, coef, Lc, yc)
                for k in range(n):
                    s_vals[k] = (coef[0] + (coef[1] * ddx[k] + coef[2] * ddy[k]) / half) * s_vals[k] + coef[3]
            else:
                for k in range(n):
                    s_vals[k] -= sm
            b0 = b1 = 0.0
            for k in range(n):
                e = s_vals[k] - t[k]
                b0 += g0[k] * e
                b1 += g1[k] * e
            d0 = i00 * b0 + i01 * b1
            d1 = i01 * b0 + i11 * b1
            cx -= d0
            cy -= d1
            if d0 * d0 + d1 * d1 < eps * eps:
                break
        out[i, 0] = cx
        out[i, 1] = cy
        ok[i] = True


@njit(cache=True, nogil=True, fastmath=_FAST)
def stereo_lk(left, right, depth, us, vs, d0, half, depth_tol, iterations, out, ok, var):
    """Sub-pixel disparity at (us, vs) by Lucas-Kanade along the row with a slanted window (the disparity
    varies over it as d + a dx + b dy, a surface plane), so that a window wide enough to average image noise
    is not biased where the surface is inclined. (A curved, six-term window was tried: no better.) Window
    pixels whose depth (``depth``, metres) differs from the centre's by more than ``depth_tol`` are left out
    (another surface). Zero-mean; the Jacobian uses the left (template) image's gradient, as the matched right
    window looks the same, so the 3x3 normal matrix is inverted once per point and each iteration samples the
    right image once per pixel; samples are cubic along the rows (:func:`_cubic_row_at`). ``var`` receives each
    disparity's variance (px^2). Twin of :func:`twistcap.flow.lk.stereo_lk_reference`."""
    H, W = left.shape[0], left.shape[1]
    n_max = (2 * half + 1) ** 2
    tl = np.empty(n_max)
    j0 = np.empty(n_max)  # Jacobian columns: -grad, -grad x, -grad y (zero-mean), x and y scaled by half
    j1 = np.empty(n_max)
    j2 = np.empty(n_max)
    px = np.empty(n_max)
    py = np.empty(n_max)
    sr = np.empty(n_max)
    for i in range(len(us)):
        ok[i] = False
        out[i] = np.nan
        var[i] = np.nan
        if not d0[i] == d0[i]:
            continue
        u, v = us[i], vs[i]
        ci, cj = int(v + 0.5), int(u + 0.5)
        if ci < 0 or ci >= H or cj < 0 or cj >= W:
            continue
        zc = depth[ci, cj]
        n = 0
        tm = 0.0
        gm = 0.0
        for dy in range(-half, half + 1):
            for dx in range(-half, half + 1):
                ii, jj = ci + dy, cj + dx
                if ii < 0 or ii >= H or jj < 0 or jj >= W:
                    continue
                z = depth[ii, jj]
                if zc == zc and not (abs(z - zc) <= depth_tol):
                    continue
                px[n] = dx
                py[n] = dy
                tl[n] = _cubic_row_at(left, u + dx, v + dy)
                j0[n] = -0.5 * (_cubic_row_at(left, u + dx + 1.0, v + dy) - _cubic_row_at(left, u + dx - 1.0, v + dy))
                tm += tl[n]
                gm += j0[n]
                n += 1
        if n < 12:
            continue
        tm /= n
        gm /= n
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        for k in range(n):
            tl[k] -= tm
            j0[k] -= gm
            j1[k] = j0[k] * px[k] / half
            j2[k] = j0[k] * py[k] / half
            a00 += j0[k] * j0[k]
            a01 += j0[k] * j1[k]
            a02 += j0[k] * j2[k]
            a11 += j1[k] * j1[k]
            a12 += j1[k] * j2[k]
            a22 += j2[k] * j2[k]
        c00 = a11 * a22 - a12 * a12  # adjugate of the symmetric normal matrix
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        c11 = a00 * a22 - a02 * a02
        c12 = a01 * a02 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        det = a00 * c00 + a01 * c01 + a02 * c02
        if a00 < 1e-6 or abs(det) < 1e-12 * max(a00 * a11 * a22, 1e-30):
            continue
        d, sa, sb = d0[i], 0.0, 0.0  # slopes per half window
        ee = 0.0
        for _ in range(iterations):
            sm = 0.0
            for k in range(n):
                x = u + px[k] - (d + (sa * px[k] + sb * py[k]) / half)
                sr[k] = _cubic_row_at(right, x, v + py[k])
                sm += sr[k]
            sm /= n
            b0 = b1 = b2 = 0.0
            ee = 0.0
            for k in range(n):
                e = tl[k] - (sr[k] - sm)
                ee += e * e
                b0 += j0[k] * e
                b1 += j1[k] * e
                b2 += j2[k] * e
            s0 = (c00 * b0 + c01 * b1 + c02 * b2) / det
            s1 = (c01 * b0 + c11 * b1 + c12 * b2) / det
            s2 = (c02 * b0 + c12 * b1 + c22 * b2) / det
            d += s0
            sa += s1
            sb += s2
            if abs(s0) < 0.002 and abs(s1) < 0.002 and abs(s2) < 0.002:
                break
        if abs(d - d0[i]) < 2.0 and abs(sa) < 0.5 * half and abs(sb) < 0.5 * half:
            out[i] = d
            ok[i] = True
            var[i] = ee / max(n - 4, 1) * c00 / det  # residual variance x (J^T J)^-1 [d, d]


@njit(cache=True, nogil=True)
def neighbour_median_residuals(points, vectors, k, out):
    """For each of the (N, 3) ``points``: the distance of its (N, 2) ``vector`` from the median (per component)
    of the vectors of its ``k`` nearest other points (brute force with a running top-k: a link has a few hundred
    flows)."""
    n = points.shape[0]
    best_d = np.empty(k)
    best_j = np.empty(k, dtype=np.int64)
    comp = np.empty(k)
    for i in range(n):
        best_d[:] = np.inf
        best_j[:] = -1
        for j in range(n):
            if j == i:
                continue
            e0, e1, e2 = points[j, 0] - points[i, 0], points[j, 1] - points[i, 1], points[j, 2] - points[i, 2]
            d = e0 * e0 + e1 * e1 + e2 * e2
            if d < best_d[k - 1]:
                m = k - 1
                while m > 0 and best_d[m - 1] > d:  # insertion into the sorted top-k
                    best_d[m] = best_d[m - 1]
                    best_j[m] = best_j[m - 1]
                    m -= 1
                best_d[m] = d
                best_j[m] = j
        r = 0.0
        for c in range(2):
            for m in range(k):
                comp[m] = vectors[best_j[m], c]
            comp.sort()
            med = comp[k // 2] if k % 2 else 0.5 * (comp[k // 2 - 1] + comp[k // 2])
            e = vectors[i, c] - med
            r += e * e
        out[i] = np.sqrt(r)
