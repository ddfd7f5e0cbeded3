"""Lucas-Kanade refinement of matched points with a same-surface mask (NumPy reference).

HCH finds which surface point a marker is; this locates it to a fraction of a pixel. The window is compared
zero-mean (a lighting change between frames is an offset) and only over pixels whose 3D point lies within
``radius`` of the centre's, so a window that straddles a depth edge follows the marker's own surface and not
the background. Measured on the synthetic forearms, OpenCV's plain window under-reads the image motion of a
twisting sleeve by 4-5 % (-0.15 px of 3.5 px), enough to under-read twist by a similar amount; the masked,
zero-mean window cuts that to about 1 %.

Inverse-compositional form (Baker & Matthews 2004): the 2x2 normal matrix comes from the template (frame a)
once; each iteration samples frame b bilinearly. ``twistcap.flow._kernels.masked_lk`` is the numba twin.
"""

from __future__ import annotations

import numpy as np


def gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients (float32) of a float32 image (edges replicated)."""
    g = np.pad(image.astype(np.float32), 1, mode="edge")
    return 0.5 * (g[1:-1, 2:] - g[1:-1, :-2]), 0.5 * (g[2:, 1:-1] - g[:-2, 1:-1])


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    H, W = img.shape
    x = np.clip(x, 0, W - 1.001)
    y = np.clip(y, 0, H - 1.001)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy) + img[y0 + 1, x0] * (1 - fx) * fy
            + img[y0 + 1, x0 + 1] * fx * fy)


def masked_lk_reference(template: np.ndarray, image: np.ndarray, points_a: np.ndarray, starts: np.ndarray,
                        initial: np.ndarray, half: int, radius_m: float, iterations: int = 15,
                        eps: float = 0.005, min_eigenvalue: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``initial`` (M, 2) positions in ``image`` of the windows around integer ``starts`` (M, 2) of
    ``template``. Returns (positions (M, 2), ok (M,)); not ok when fewer than 12 same-surface pixels, or
    when the smaller eigenvalue of the (per-pixel averaged) normal matrix is below ``min_eigenvalue``."""
    T = template.astype(np.float32)
    I = image.astype(np.float32)
    gx, gy = gradients(T)
    H, W = T.shape
    out = np.full((len(starts), 2), np.nan)
    ok = np.zeros(len(starts), dtype=bool)
    dy, dx = np.mgrid[-half:half + 1, -half:half + 1]
    dx, dy = dx.ravel(), dy.ravel()
    for i, ((u, v), (iu, iv)) in enumerate(zip(starts, initial)):
        if not (np.isfinite(iu) and np.isfinite(iv)):
            continue
        xs, ys = u + dx, v + dy
        inside = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
        xs, ys = np.clip(xs, 0, W - 1), np.clip(ys, 0, H - 1)
        d3 = np.linalg.norm(points_a[ys, xs].astype(np.float64) - points_a[v, u].astype(np.float64), axis=1)
        m = inside & (d3 <= radius_m)
        n = int(m.sum())
        if n < 12:
            continue
        t = T[ys[m], xs[m]].astype(np.float64)
        t -= t.mean()
        G = np.stack([gx[ys[m], xs[m]], gy[ys[m], xs[m]]], axis=1).astype(np.float64)
        G -= G.mean(axis=0)
        A = G.T @ G
        if np.linalg.eigvalsh(A / n)[0] < min_eigenvalue:
            continue
        Ainv = np.linalg.inv(A)
        cx, cy = float(iu), float(iv)
        for _ in range(iterations):
            s = _bilinear(I, cx + dx[m], cy + dy[m])
            e = (s - s.mean()) - t
            d = Ainv @ (G.T @ e)
            cx -= d[0]
            cy -= d[1]
            if d @ d < eps * eps:
                break
        out[i] = cx, cy
        ok[i] = True
    return out, ok


def stereo_lk_reference(left: np.ndarray, right: np.ndarray, us: np.ndarray, vs: np.ndarray, d0: np.ndarray,
                        half: int, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel disparity by 1-D Lucas-Kanade along rectified rows (NumPy reference of the kernel).

    SGBM's disparity is good to a fifth of a pixel on these scenes and its sub-pixel interpolation locks to
    the pixel grid, a pattern that does not move with the surface; refining at the points that are
    matched between frames removes that from the flows."""
    out = np.full(len(us), np.nan)
    ok = np.zeros(len(us), dtype=bool)
    dy, dx = np.mgrid[-half:half + 1, -half:half + 1]
    dx, dy = dx.ravel().astype(np.float64), dy.ravel().astype(np.float64)
    L, R = left.astype(np.float64), right.astype(np.float64)
    for i, (u, v, d) in enumerate(zip(us, vs, d0)):
        if not np.isfinite(d):
            continue
        t = _bilinear(L, u + dx, v + dy)
        t = t - t.mean()
        d_start = d
        good = True
        for _ in range(iterations):
            s = _bilinear(R, u + dx - d, v + dy)
            g = 0.5 * (_bilinear(R, u + dx - d + 1.0, v + dy) - _bilinear(R, u + dx - d - 1.0, v + dy))
            e = (s - s.mean()) - t
            g = g - g.mean()
            den = float(g @ g)
            if den < 1e-6:
                good = False
                break
            step = float(g @ e) / den
            d += step
            if abs(step) < 0.005:
                break
        if good and abs(d - d_start) < 2.0:
            out[i], ok[i] = d, True
    return out, ok
