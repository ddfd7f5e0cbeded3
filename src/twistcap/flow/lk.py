"""Lucas-Kanade refinement of matched points with a same-surface mask (NumPy reference).

HCH finds which surface point a marker is; this locates it to a fraction of a pixel. The window is compared
zero-mean (a lighting change between frames is an offset) and only over pixels whose 3D point lies within
``radius`` of the centre's, so a window that straddles a depth edge follows the marker's own surface and not
the background. Measured on the synthetic forearms, OpenCV's plain window under-reads the image motion of a
twisting sleeve by 4-5 % (-0.15 px of 3.5 px), enough to under-read twist by a similar amount; the masked,
zero-mean window cuts that to about 1 %.

Inverse-compositional form (Baker & Matthews 2004): the 2x2 normal matrix comes from the template (frame a)
once; each iteration samples frame b bilinearly. ``twistcap.flow._lk_kernels.masked_lk`` is the numba twin.
"""

from __future__ import annotations

import cv2
import numpy as np


def gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients (float32) of a float32 image (edges replicated): 0.5 (I[x+1] - I[x-1]),
    by OpenCV's unsmoothed Sobel (the same numbers as NumPy differences of the padded image, six times faster)."""
    image = np.asarray(image, dtype=np.float32)
    return (cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE),
            cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE))


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    H, W = img.shape
    x = np.clip(x, 0, W - 1.001)
    y = np.clip(y, 0, H - 1.001)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy) + img[y0 + 1, x0] * (1 - fx) * fy
            + img[y0 + 1, x0 + 1] * fx * fy)


def _keys(t: np.ndarray) -> np.ndarray:
    """Keys' cubic convolution kernel (a = -0.5)."""
    t = np.abs(t)
    return np.where(t < 1, (1.5 * t - 2.5) * t * t + 1, np.where(t < 2, ((-0.5 * t + 2.5) * t - 4) * t + 2, 0.0))


def _cubic_row(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cubic (Keys) along the rows, linear across them. Bilinear interpolation blurs by an amount that depends
    on the fractional position, so a window at a sub-pixel x sees a softer image than one on whole pixels;
    with stereo depths measured at both (flow starts on the pixel grid, ends between pixels) that difference
    turns up as disparity, and as motion. Across the rows both images are sampled at the same fractional y,
    so linear is enough there. Measured on the synthetic stereo forearms at 1 Hz: rate RMSE 0.74/1.35 ->
    0.71/1.23 deg/frame (full bicubic 0.69/1.23 at 1.5x the cost)."""
    H, W = img.shape
    x = np.clip(x, 1, W - 2.001)
    y = np.clip(y, 0, H - 1.001)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    rows = [sum(img[y0 + m, x0 + n] * _keys(fx - n) for n in range(-1, 3)) for m in (0, 1)]
    return rows[0] * (1 - fy) + rows[1] * fy


def surface_depth(surface: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Depth at which rays (..., 3) with z = 1 meet a local quadric surface (15,) (``_surface_kernels``): along a
    ray the height above the plane, less the quadric's, is a quadratic in the depth; its root nearer the plane.
    The plane's depth where the ray misses the quadric or the root lies 5 cm or more from the surface's centroid;
    NaN for rays along the plane."""
    c, n, t1 = surface[:3], surface[3:6], surface[6:9]
    t2 = np.cross(n, t1)
    q0, q1, q2, q3, q4, q5 = surface[9:]
    rn, ra, rb = rays @ n, rays @ t1, rays @ t2
    ca, cb, cn = c @ t1, c @ t2, c @ n
    A = -(q3 * ra ** 2 + q4 * ra * rb + q5 * rb ** 2)
    B = rn - q1 * ra - q2 * rb + 2 * q3 * ra * ca + q4 * (ra * cb + rb * ca) + 2 * q5 * rb * cb
    C = -cn - (q0 - q1 * ca - q2 * cb + q3 * ca ** 2 + q4 * ca * cb + q5 * cb ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = B * B - 4 * A * C
        den = np.where(B >= 0, -B - np.sqrt(disc), -B + np.sqrt(disc))
        lam = 2 * C / den
        missed = ~(disc >= 0) | ~(np.abs(den) > 1e-12) | ~(np.abs(lam - c[2]) < 0.05)
        plane = np.where(np.abs(rn) > 1e-9, cn / rn, np.nan)
    return np.where(missed, plane, lam)


def masked_lk_reference(template: np.ndarray, image: np.ndarray, points_a: np.ndarray, starts: np.ndarray,
                        initial: np.ndarray, half: int, radius_m: float, iterations: int = 15,
                        eps: float = 0.005, min_eigenvalue: float = 1e-3, symmetric: bool = False,
                        motion: np.ndarray | None = None, intrinsics: np.ndarray | None = None, gain: bool = False,
                        surfaces: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``initial`` (M, 2) positions in ``image`` of the windows around integer ``starts`` (M, 2) of
    ``template``. Returns (positions (M, 2), ok (M,)); not ok when fewer than 12 same-surface pixels, or
    when the smaller eigenvalue of the (per-pixel averaged) normal matrix is below ``min_eigenvalue``.

    ``symmetric``: a window pixel is used only when its mirror image through the centre is on the same
    surface too. A window measures one translation for a motion that varies across it; with the plain
    surface mask a window at a limb's flank is cut on its outer side, so the texture that drives the fit
    lies inward, where a twisting limb's image moves more, and the flank reads the inner motion. Measured on
    the accepted flows of the synthetic benchmark motions (1 Hz twist, Qualisys walk): the twist's share of
    the image motion (what an affine motion does not explain) is read 11-20 % short with the plain mask and
    within 4 % with the symmetric one; at the fastest twist (14 deg/frame) 38 % and 24 % short, the rest being
    the window's average over the curved motion profile.

    ``motion`` (4x4), ``intrinsics`` (fx, fy, cx, cy) and ``surfaces`` (M, 15: each window's quadric surface,
    :mod:`twistcap.flow._surface_kernels`): each window pixel, lifted onto its window's surface along its ray, is
    compared where the predicted rigid motion takes it relative to the centre (a warped window: the twist's image
    motion varies across a window, and a translating one read the image motion of the synthetic forearms 1.4 %
    short; warped, 0.1 %).
    ``gain``: the sampled window is compared under a gain varying linearly across it, and an offset (shading that
    changes as a surface turns through it)."""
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
        if symmetric:  # dx, dy run over a square centred on 0: the reversed order is the mirror image
            m &= m[::-1]
        ox, oy = dx.astype(np.float64), dy.astype(np.float64)
        if motion is not None:
            fx, fy, cx0, cy0 = intrinsics
            surface = surfaces[i]

            def lifted(px: np.ndarray, py: np.ndarray) -> np.ndarray:
                rays = np.stack([(px - cx0) / fx, (py - cy0) / fy, np.ones(np.shape(px))], axis=-1)
                return rays * surface_depth(surface, rays)[..., None] @ motion[:3, :3].T + motion[:3, 3]

            moved, centre = lifted(xs.astype(np.float64), ys.astype(np.float64)), lifted(np.float64(u), np.float64(v))
            with np.errstate(invalid="ignore", divide="ignore"):
                pu, pv = fx * moved[:, 0] / moved[:, 2] + cx0, fy * moved[:, 1] / moved[:, 2] + cy0
                cu, cv = fx * centre[0] / centre[2] + cx0, fy * centre[1] / centre[2] + cy0
            if not (np.isfinite(cu) and np.isfinite(cv)):
                continue
            ox, oy = pu - cu, pv - cv
            m &= np.isfinite(ox) & np.isfinite(oy)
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
            s = _bilinear(I, cx + ox[m], cy + oy[m])
            if gain:  # a gain varying linearly across the window, and an offset
                cols = np.stack([s, s * ox[m] / half, s * oy[m] / half, np.ones_like(s)], axis=1)
                coef = np.linalg.solve(cols.T @ cols + 1e-9 * np.eye(4), cols.T @ t)
                s = cols @ coef
            else:
                s = s - s.mean()
            e = s - t
            d = Ainv @ (G.T @ e)
            cx -= d[0]
            cy -= d[1]
            if d @ d < eps * eps:
                break
        out[i] = cx, cy
        ok[i] = True
    return out, ok


def stereo_lk_reference(left: np.ndarray, right: np.ndarray, depth: np.ndarray, us: np.ndarray, vs: np.ndarray,
                        d0: np.ndarray, half: int, depth_tol_m: float, iterations: int = 10
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel disparity at (us, vs) of a rectified pair by Lucas-Kanade along the rows with a slanted
    window (NumPy reference of ``_kernels.stereo_lk``).

    SGBM's disparity is good to a fifth of a pixel on these scenes and its sub-pixel interpolation locks to
    the pixel grid, a pattern that does not move with the surface; refining at the points that are matched
    between frames removes that from the flows. The disparity varies over the window as d + a dx + b dy (the
    surface's plane): a fronto-parallel window on a limb's inclined flanks is biased, and the bias turns
    with the limb. Measured on the synthetic stereo forearms: start-depth error median 1.7 mm with a
    fronto-parallel 9x9 window, 1.1-1.2 mm slanted 9x9 to 11x11 (wider windows bend over the limb's
    curvature). Window pixels whose depth differs from the centre's by more than ``depth_tol_m`` are left
    out. Zero-mean residuals; Gauss-Newton on (d, a, b) with the template's gradient."""
    out = np.full(len(us), np.nan)
    var = np.full(len(us), np.nan)
    ok = np.zeros(len(us), dtype=bool)
    H, W = left.shape
    dyg, dxg = np.mgrid[-half:half + 1, -half:half + 1]
    L, R = left.astype(np.float64), right.astype(np.float64)
    for i, (u, v, d) in enumerate(zip(us, vs, d0)):
        if not np.isfinite(d):
            continue
        ci, cj = int(v + 0.5), int(u + 0.5)
        if not (0 <= ci < H and 0 <= cj < W):
            continue
        ii, jj = ci + dyg.ravel(), cj + dxg.ravel()
        inside = (ii >= 0) & (ii < H) & (jj >= 0) & (jj < W)
        dx, dy = dxg.ravel()[inside].astype(np.float64), dyg.ravel()[inside].astype(np.float64)
        zc = depth[ci, cj]
        if np.isfinite(zc):
            same = np.abs(depth[ii[inside], jj[inside]] - zc) <= depth_tol_m
            dx, dy = dx[same], dy[same]
        if len(dx) < 12:
            continue
        t = _cubic_row(L, u + dx, v + dy)
        t = t - t.mean()
        # Jacobian from the template's gradient (the matched right window looks the same): fixed per point.
        g = -0.5 * (_cubic_row(L, u + dx + 1.0, v + dy) - _cubic_row(L, u + dx - 1.0, v + dy))
        g = g - g.mean()
        J = np.stack([g, g * dx / half, g * dy / half], axis=1)
        A = J.T @ J
        if A[0, 0] < 1e-6 or abs(np.linalg.det(A)) < 1e-12 * max(A[0, 0] * A[1, 1] * A[2, 2], 1e-30):
            continue
        Ainv = np.linalg.inv(A)
        p = np.array([d, 0.0, 0.0])  # disparity, slopes per half window
        for _ in range(iterations):
            s = _cubic_row(R, u + dx - (p[0] + (p[1] * dx + p[2] * dy) / half), v + dy)
            e = t - (s - s.mean())
            step = Ainv @ (J.T @ e)
            p += step
            if np.all(np.abs(step) < 0.002):
                break
        if abs(p[0] - d) < 2.0 and abs(p[1]) < 0.5 * half and abs(p[2]) < 0.5 * half:
            out[i], ok[i] = p[0], True
            var[i] = float(e @ e) / max(len(dx) - 4, 1) * Ainv[0, 0]  # residual variance x (J^T J)^-1 [d, d]
    return out, ok, var

