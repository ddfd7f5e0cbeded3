"""numba kernels of the Lucas-Kanade refinement of the flows: ``masked_lk`` (RGB-D: windows warped by the
predicted motion, on the neighbourhood's quadric surface, with a gain field and an offset) and ``stereo_lk`` (the
disparity of a rectified pair), twins of the NumPy reference in :mod:`twistcap.flow.lk` (tests/test_flow.py,
tests/test_stereo.py)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._numba import FASTMATH as _FAST
from .._numba import add_moments4, solve_spd, symmetric_adjugate3
from ._surface_kernels import depth_on_ray, ray_terms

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
def _predicted_px(terms, y, x, motion, k):
    """Where the point seen at pixel (x, y) on a window's surface (``terms``: ``_surface_kernels.ray_terms``)
    projects after the rigid ``motion`` (4x4): (u, v), NaN if unknown."""
    rx, ry = (x - k[2]) / k[0], (y - k[3]) / k[1]
    depth = depth_on_ray(terms, rx, ry)
    if not depth > 0:
        return np.nan, np.nan
    px, py, pz = rx * depth, ry * depth, depth
    X = motion[0, 0] * px + motion[0, 1] * py + motion[0, 2] * pz + motion[0, 3]
    Y = motion[1, 0] * px + motion[1, 1] * py + motion[1, 2] * pz + motion[1, 3]
    Z = motion[2, 0] * px + motion[2, 1] * py + motion[2, 2] * pz + motion[2, 3]
    if not Z > 0:
        return np.nan, np.nan
    return k[0] * X / Z + k[2], k[1] * Y / Z + k[3]


@njit(cache=True, nogil=True, fastmath=_FAST)
def masked_lk(T, gx, gy, I, points_a, starts, initial, half, radius, iterations, eps, min_eigenvalue, out, ok,
              symmetric, motion, intrinsics, surfaces, warp, gain):
    """Twin of :func:`twistcap.flow.lk.masked_lk_reference` (``gx``, ``gy`` from its ``gradients``).

    ``warp``: each window pixel is sampled where the predicted rigid ``motion`` (4x4, camera frame) moves it
    relative to the centre, so that the translation solved for is the centre's even where the motion varies across
    the window (a turning limb). The window's surface is the quadric fitted to its neighbourhood (``surfaces``
    (M, 15), :mod:`twistcap.flow._surface_kernels`; pixels are lifted onto it along their rays with
    ``intrinsics`` fx, fy, cx, cy, and moved points projected the same way): raw depths' noise, times the
    rotation, would move the pixels around.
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
        terms = ray_terms(surfaces[i])  # NaN when there is no warp
        if warp:
            cu, cv = _predicted_px(terms, v, u, motion, intrinsics)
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
                    wu, wv = _predicted_px(terms, y, x, motion, intrinsics)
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
                m = (0.0,) * 14
                for k in range(n):
                    c0 = s_vals[k]
                    m = add_moments4(m, c0, c0 * ddx[k] / half, c0 * ddy[k] / half, t[k])
                m03, m13, m23, q3, m00, m01, m02, q0, m11, m12, q1, m22, q2, _ = m
                M[0, 0], M[0, 1], M[0, 2], M[0, 3] = m00, m01, m02, m03
                M[1, 1], M[1, 2], M[1, 3] = m11, m12, m13
                M[2, 2], M[2, 3], M[3, 3] = m22, m23, float(n)
                r4[0], r4[1], r4[2], r4[3] = q0, q1, q2, q3
                solve_spd(M, r4, 4, coef, Lc, yc)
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
        c00, c01, c02, c11, c12, c22, det = symmetric_adjugate3(a00, a01, a02, a11, a12, a22)  # normal matrix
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
