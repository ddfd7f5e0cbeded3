"""numba kernels for the per-blob hot path, each the twin of a NumPy function that defines it.

``blob_position`` == :func:`twistcap.markers.centroid.marker_position` applied to ``points[rows, cols]``;
``mean_hsv_at`` == :func:`twistcap.markers.hsv.mean_hsv`; ``component_pixels`` == ``np.nonzero(labels == k)``
(all checked by tests/test_markers_centroid.py). The NumPy versions stay the reference; these exist
because the tracker's budget is tens of microseconds per marker and NumPy's per-call overhead alone
is larger on 200-pixel blobs.
"""

from __future__ import annotations

import numpy as np

from numba import njit

from .._numba import symmetric_adjugate3


def _upper_median(x):
    """Upper median, computed in place by quickselect (x is scratch)."""
    k = len(x) // 2
    lo, hi = 0, len(x) - 1
    while lo < hi:
        pivot = x[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while x[i] < pivot:
                i += 1
            while x[j] > pivot:
                j -= 1
            if i <= j:
                x[i], x[j] = x[j], x[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return x[k]


def _solve3(A, b):
    c0, c1, c2, c3, c4, c5, det = symmetric_adjugate3(A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2])
    out = np.empty(3)
    if abs(det) < 1e-18:
        out[:] = np.nan
        return out
    out[0] = (c0 * b[0] + c1 * b[1] + c2 * b[2]) / det
    out[1] = (c1 * b[0] + c3 * b[1] + c4 * b[2]) / det
    out[2] = (c2 * b[0] + c4 * b[1] + c5 * b[2]) / det
    return out


def _blob_position(points, rows, cols, radius, outlier_m, iterations):
    # Explicit loops: no temporaries, so a 250-pixel blob costs a few microseconds.
    n = len(rows)
    p = np.empty((n, 3))
    m = 0
    for i in range(n):
        z = points[rows[i], cols[i], 2]
        if z == z:
            p[m, 0] = points[rows[i], cols[i], 0]
            p[m, 1] = points[rows[i], cols[i], 1]
            p[m, 2] = z
            m += 1
    out = np.full(3, np.nan)
    if m == 0:
        return out
    keep = np.ones(m, dtype=np.bool_)
    if m >= 3:
        med = _upper_median(p[:m, 2].copy())
        for i in range(m):
            keep[i] = abs(p[i, 2] - med) <= outlier_m
    cnt = 0
    mean = np.zeros(3)
    for i in range(m):
        if keep[i]:
            mean[0] += p[i, 0]
            mean[1] += p[i, 1]
            mean[2] += p[i, 2]
            cnt += 1
    mean /= cnt
    if radius <= 0 or cnt < 6:
        return mean
    norm = np.sqrt(mean[0] ** 2 + mean[1] ** 2 + mean[2] ** 2)
    c = mean + (2.0 * radius / 3.0) * mean / norm
    r = np.empty(m)
    A = np.empty((3, 3))
    g = np.empty(3)
    for it in range(iterations):
        if it == 0 and cnt > 12:
            # Residuals at the start point, then drop points far off the sphere (flying pixels).
            k = 0
            rk = np.empty(cnt)
            for i in range(m):
                if keep[i]:
                    dx, dy, dz = p[i, 0] - c[0], p[i, 1] - c[1], p[i, 2] - c[2]
                    r[i] = np.sqrt(dx * dx + dy * dy + dz * dz) - radius
                    rk[k] = r[i]
                    k += 1
            med_r = _upper_median(rk.copy())
            for i in range(cnt):
                rk[i] = abs(rk[i] - med_r)
            limit = max(4.0 * 1.4826 * _upper_median(rk), 0.002)
            kept = 0
            for i in range(m):
                if keep[i] and abs(r[i] - med_r) <= limit:
                    kept += 1
            if kept >= 6 and kept < cnt:
                for i in range(m):
                    if keep[i] and abs(r[i] - med_r) > limit:
                        keep[i] = False
                cnt = kept
        A[:, :] = 0.0
        g[:] = 0.0
        for i in range(m):
            if not keep[i]:
                continue
            dx, dy, dz = p[i, 0] - c[0], p[i, 1] - c[1], p[i, 2] - c[2]
            dist = max(np.sqrt(dx * dx + dy * dy + dz * dz), 1e-9)
            ux, uy, uz = dx / dist, dy / dist, dz / dist
            ri = dist - radius
            A[0, 0] += ux * ux
            A[0, 1] += ux * uy
            A[0, 2] += ux * uz
            A[1, 1] += uy * uy
            A[1, 2] += uy * uz
            A[2, 2] += uz * uz
            g[0] += ux * ri
            g[1] += uy * ri
            g[2] += uz * ri
        step = _solve3(A, g)
        if step[0] != step[0]:
            break
        c = c + step
        if step[0] ** 2 + step[1] ** 2 + step[2] ** 2 < 1e-14:
            break
    d0, d1, d2 = c[0] - mean[0], c[1] - mean[1], c[2] - mean[2]
    if not d0 * d0 + d1 * d1 + d2 * d2 <= radius * radius:  # a sliver sent the fit astray: keep the shift
        return mean + (2.0 * radius / 3.0) * mean / norm
    return c


_upper_median = njit(cache=True)(_upper_median)
_solve3 = njit(cache=True)(_solve3)
blob_position = njit(cache=True)(_blob_position)


def _component_pixels(labels, k, x, y, w, h, u0, v0):
    """Global (rows, cols) of label ``k`` inside the bounding box (x, y, w, h) of a window at (u0, v0)."""
    n = 0
    for r in range(y, y + h):
        for c in range(x, x + w):
            if labels[r, c] == k:
                n += 1
    rows = np.empty(n, dtype=np.int64)
    cols = np.empty(n, dtype=np.int64)
    n = 0
    for r in range(y, y + h):
        for c in range(x, x + w):
            if labels[r, c] == k:
                rows[n] = r + v0
                cols[n] = c + u0
                n += 1
    return rows, cols


def _mean_hsv(hsv, rows, cols, u0, v0, hue_reference):
    """Mean (H, S, V) of window pixels at global (rows, cols); hue averaged circularly around the reference."""
    sh = 0.0
    ss = 0.0
    sv = 0.0
    n = len(rows)
    for i in range(n):
        px = hsv[rows[i] - v0, cols[i] - u0]
        dh = (px[0] - hue_reference + 90.0) % 180.0 - 90.0
        sh += dh
        ss += px[1]
        sv += px[2]
    out = np.empty(3)
    out[0] = (hue_reference + sh / n) % 180.0
    out[1] = ss / n
    out[2] = sv / n
    return out


component_pixels = njit(cache=True)(_component_pixels)
mean_hsv_at = njit(cache=True)(_mean_hsv)
