"""numba kernels of the local surface around a pixel of a point map: the quadric that Lucas-Kanade windows are
warped on (``fit_surfaces``, ``ray_terms``, ``depth_on_ray``), and the plane that lifts a flow's ends to 3D
(``lift_on_rays``).

A window's pixels are lifted onto this surface, moved by the predicted motion and projected again
(:func:`twistcap.flow._lk_kernels.masked_lk`). A plane is not enough there: at a limb's flank the surface curves
away within the window, and a plane puts the outer pixels where they would move faster than they do, which read
the twist 2 % short on noise-free renders. Raw depths have the curvature but also each pixel's noise.

A surface is 15 numbers: centroid (3), unit normal towards the camera (3), first in-plane axis t1 (3; the second is
n x t1) and the height above the plane h(x, y) = q0 + q1 x + q2 y + q3 x^2 + q4 x y + q5 y^2 (6, metres), with
x, y the in-plane coordinates from the centroid.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._numba import FASTMATH as _FAST
from .._numba import add_moments3, add_quadric_moments, solve_spd, symmetric_adjugate3
from ._hch_kernels import _neighbours

SURFACE_SIZE = 15


@njit(cache=True, nogil=True, fastmath=_FAST, inline="always")
def _in_plane_axes(nx, ny, nz):
    """Two unit axes completing the unit normal n to a right-handed frame (t1, t2, n)."""
    # t1 = n x e_y, or n x e_x where n is close to e_y
    if abs(ny) < 0.9:
        ax, ay, az = -nz, 0.0, nx
    else:
        ax, ay, az = 0.0, nz, -ny
    s = math.sqrt(ax * ax + ay * ay + az * az)
    ax, ay, az = ax / s, ay / s, az / s
    return ax, ay, az, ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax


@njit(cache=True, nogil=True, inline="always")
def _neighbourhood(points, u, v, radius, fx, min_points, step=1):
    """``_neighbours`` of pixel (u, v), every ``step`` pixels, and their count, the count 0 where the pixel is
    outside the image or has fewer than ``min_points`` neighbours."""
    if u < 0 or u >= points.shape[1] or v < 0 or v >= points.shape[0]:
        return np.empty((0, 6)), 0
    buf, n = _neighbours(points, u, v, radius, fx, step)
    return buf, (n if n >= min_points else 0)


@njit(cache=True, nogil=True, fastmath=_FAST, inline="always")
def _ray_plane(buf, n, px, py, pz):
    """The plane of the first n neighbours from ``_neighbours`` of the point (px, py, pz), fitted along the rays:
    on a plane 1/z is linear in the ray's (x, y), and an ordinary least-squares fit of the neighbours' 1/z on
    their rays' (x, y) has its errors in the fitted variable only, where a depth sensor has them (a principal-
    axes fit takes them as across the plane, and tilts the plane as noise grows). Returns (a, b, g, ok):
    1/z = a x + b y + g on the plane."""
    x0, y0, w0 = px / pz, py / pz, 1.0 / pz
    m = (0.0,) * 9
    for k in range(n):  # about the centre's ray, for precision
        qz = pz + buf[k, 2]
        m = add_moments3(m, (px + buf[k, 0]) / qz - x0, (py + buf[k, 1]) / qz - y0, 1.0 / qz - w0)
    sx, sy, sw, sxx, sxy, sxw, syy, syw, _ = m
    c00, c01, c02, c11, c12, c22, det = symmetric_adjugate3(sxx, sxy, sx, syy, sy, float(n))
    if not abs(det) > 0:
        return 0.0, 0.0, 0.0, False
    a = (c00 * sxw + c01 * syw + c02 * sw) / det
    b = (c01 * sxw + c11 * syw + c12 * sw) / det
    c = (c02 * sxw + c12 * syw + c22 * sw) / det
    return a, b, w0 + c - a * x0 - b * y0, True


@njit(cache=True, nogil=True, fastmath=_FAST)
def fit_surfaces(points, fx, us, vs, rays, radius, min_points, out, lifted, step=1):
    """``out`` (N, 15): the quadric surface (module docstring) of the neighbourhood within ``radius`` of each
    integer pixel (us, vs), gathered every ``step`` pixels, and ``lifted`` (N, 3): where the viewing ray ``rays``
    (N, 2; normalised x, y) meets its plane (as :func:`lift_on_rays`); NaN where it has fewer than ``min_points``
    points."""
    M = np.zeros((6, 6))
    r = np.zeros(6)
    q = np.zeros(6)
    L = np.zeros((6, 6))
    y6 = np.zeros(6)
    for i in range(len(us)):
        out[i, :] = np.nan
        lifted[i, 0] = lifted[i, 1] = lifted[i, 2] = np.nan
        buf, n = _neighbourhood(points, us[i], vs[i], radius, fx, min_points, step)
        if n == 0:
            continue
        u, v = us[i], vs[i]
        px, py, pz = points[v, u, 0], points[v, u, 1], points[v, u, 2]
        a, b, g, fitted = _ray_plane(buf, n, px, py, pz)
        norm = math.sqrt(a * a + b * b + g * g)
        if not fitted or not norm > 0:
            continue
        inv = a * rays[i, 0] + b * rays[i, 1] + g
        if inv > 0:
            lifted[i, 0], lifted[i, 1], lifted[i, 2] = rays[i, 0] / inv, rays[i, 1] / inv, 1.0 / inv
        mx = my = mz = 0.0
        for k in range(n):
            mx += buf[k, 0]
            my += buf[k, 1]
            mz += buf[k, 2]
        mx, my, mz = mx / n, my / n, mz / n
        cx, cy, cz = px + mx, py + my, pz + mz
        nx, ny, nz = -a / norm, -b / norm, -g / norm  # a X + b Y + g Z = 1 on the plane: -(a, b, g) faces the camera
        ax, ay, az, bx, by, bz = _in_plane_axes(nx, ny, nz)
        # least squares of the heights h on (1, x, y, x^2, xy, y^2), x and y in radii: the moments of x^i y^j up to
        # the fourth order fill the normal matrix
        m = (0.0,) * 21
        for k in range(n):
            dx, dy, dz = buf[k, 0] - mx, buf[k, 1] - my, buf[k, 2] - mz
            m = add_quadric_moments(m, (dx * ax + dy * ay + dz * az) / radius, (dx * bx + dy * by + dz * bz) / radius,
                                    dx * nx + dy * ny + dz * nz)
        s00, s10, s01, s20, s11, s02, s30, s21, s12, s03, s40, s31, s22, s13, s04, h0, h1, h2, h3, h4, h5 = m
        M[0, 0], M[0, 1], M[0, 2], M[0, 3], M[0, 4], M[0, 5] = s00, s10, s01, s20, s11, s02
        M[1, 1], M[1, 2], M[1, 3], M[1, 4], M[1, 5] = s20, s11, s30, s21, s12
        M[2, 2], M[2, 3], M[2, 4], M[2, 5] = s02, s21, s12, s03
        M[3, 3], M[3, 4], M[3, 5] = s40, s31, s22
        M[4, 4], M[4, 5] = s22, s13
        M[5, 5] = s04
        r[0], r[1], r[2], r[3], r[4], r[5] = h0, h1, h2, h3, h4, h5
        for a in range(6):  # a small ridge: a neighbourhood cut to a strip leaves its curvature across unknown
            M[a, a] += 1e-6 * n
        solve_spd(M, r, 6, q, L, y6)
        out[i, 0], out[i, 1], out[i, 2] = cx, cy, cz
        out[i, 3], out[i, 4], out[i, 5] = nx, ny, nz
        out[i, 6], out[i, 7], out[i, 8] = ax, ay, az
        if max(abs(q[3]), 0.5 * abs(q[4]), abs(q[5])) > 0.5 * radius:
            q[:] = 0.0  # curving within its own radius: an edge or a fold, not a smooth patch; the plane then
        out[i, 9], out[i, 10], out[i, 11] = q[0], q[1] / radius, q[2] / radius
        out[i, 12], out[i, 13], out[i, 14] = q[3] / radius ** 2, q[4] / radius ** 2, q[5] / radius ** 2


@njit(cache=True, nogil=True, fastmath=_FAST, inline="always")
def ray_terms(s):
    """Per-surface terms of :func:`depth_on_ray` for surface ``s`` (15,): along a viewing ray (rx, ry, 1) at
    depth lam the height above the plane, less the quadric's, is A lam^2 + B lam + C with
    A = -(q3 ra^2 + q4 ra rb + q5 rb^2), B = rn + beta_a ra + beta_b rb and C constant, where ra, rb, rn are the
    ray's components along t1, t2 and n. Returns (t1, t2, n (9), beta_a, beta_b, C, q3, q4, q5, centroid depth,
    c.n)."""
    cx, cy, cz, nx, ny, nz = s[0], s[1], s[2], s[3], s[4], s[5]
    ax, ay, az = s[6], s[7], s[8]
    bx, by, bz = ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax
    ca, cb, cn = cx * ax + cy * ay + cz * az, cx * bx + cy * by + cz * bz, cx * nx + cy * ny + cz * nz
    q0, q1, q2, q3, q4, q5 = s[9], s[10], s[11], s[12], s[13], s[14]
    beta_a = 2.0 * q3 * ca + q4 * cb - q1
    beta_b = q4 * ca + 2.0 * q5 * cb - q2
    C = -cn - (q0 - q1 * ca - q2 * cb + q3 * ca * ca + q4 * ca * cb + q5 * cb * cb)
    return (ax, ay, az, bx, by, bz, nx, ny, nz, beta_a, beta_b, C, q3, q4, q5, cz, cn)


@njit(cache=True, nogil=True, fastmath=_FAST, inline="always")
def depth_on_ray(w, rx, ry):
    """Depth (z) at which the viewing ray (rx, ry, 1) meets the surface of ``w`` = :func:`ray_terms`: the root of
    the quadratic nearer the plane (it tends to -C / B as the curvature vanishes). Where the ray misses the
    quadric, or the root lies 5 cm or more from the surface's centroid: the plane's depth (NaN for a ray along
    the plane)."""
    ra = w[0] * rx + w[1] * ry + w[2]
    rb = w[3] * rx + w[4] * ry + w[5]
    rn = w[6] * rx + w[7] * ry + w[8]
    A = -(w[12] * ra * ra + w[13] * ra * rb + w[14] * rb * rb)
    B = rn + w[9] * ra + w[10] * rb
    C = w[11]
    disc = B * B - 4.0 * A * C
    if disc >= 0.0:
        den = -B - math.sqrt(disc) if B >= 0.0 else -B + math.sqrt(disc)
        if abs(den) > 1e-12:
            lam = 2.0 * C / den
            if abs(lam - w[15]) < 0.05:
                return lam
    # the ray passes the quadric by: the plane's depth
    return w[16] / rn if abs(rn) > 1e-9 else np.nan


@njit(cache=True, nogil=True, fastmath=_FAST)
def ray_depth(s, rx, ry):
    """:func:`depth_on_ray` for one surface ``s`` (15,) and ray (tests; the kernels take ``ray_terms`` once per
    window)."""
    return depth_on_ray(ray_terms(s), rx, ry)


@njit(cache=True, nogil=True, fastmath=_FAST)
def lift_on_rays(points, fx, us, vs, rays, radius, min_points, out):
    """``out`` (N, 3): where each viewing ray ``rays`` (N, 2; normalised x, y) meets the plane fitted along the
    rays (``_ray_plane``) to the neighbourhood of integer pixel (us, vs); NaN where the neighbourhood has fewer
    than ``min_points`` points."""
    for i in range(len(us)):
        out[i, 0] = out[i, 1] = out[i, 2] = np.nan
        buf, n = _neighbourhood(points, us[i], vs[i], radius, fx, min_points)
        if n == 0:
            continue
        u, v = us[i], vs[i]
        a, b, g, fitted = _ray_plane(buf, n, points[v, u, 0], points[v, u, 1], points[v, u, 2])
        inv = a * rays[i, 0] + b * rays[i, 1] + g
        if not (fitted and inv > 0):
            continue
        z = 1.0 / inv
        out[i, 0], out[i, 1], out[i, 2] = rays[i, 0] * z, rays[i, 1] * z, z
