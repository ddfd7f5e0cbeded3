"""numba kernels of the twist stage. Each of the first two is the twin of a NumPy reference checked by
tests/test_twist.py: the joint fit's Gauss-Newton step (:func:`twistcap.twist.estimate.normal_equations`: one pass
over the flows instead of a dozen (N, 4, 6) NumPy temporaries) and the link's selection box
(:func:`twistcap.twist.select.link_region_reference`: one pass over the box's pixels instead of ~30 array
operations, 1.5 -> 0.4 ms per link and frame). ``joint_iterations`` runs the joint fit's iterations around the
step (its per-iteration NumPy calls had cost more than the step itself); ``robust_rigid`` the RANSAC and Kabsch
fit of :func:`twistcap.twist.estimate.robust_rigid`."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def normal_equations(d, s, s_meas, R, t, end, B, ws, inliers, assemble, H, rhs, r, Jtg, gtr, gg, axis, centre, xi,
                     gamma):
    """Fill, for every flow, r (N, 4), Jtg (N, 7), gtr (N,), gg (N,) and, if ``assemble``, H (7, 7) and rhs (7,)
    summed over the inliers.

    Per flow the start point X = s d is first turned about the limb's axis line (``axis`` through ``centre``) by
    ``gamma * xi`` (the twist that varies along the limb), Y = Rot(gamma xi) (X - c) + c; the residuals are
    r = [ws (s - s_meas), B (R Y + t - end)]; the Jacobian for (rotation, translation, gamma) has rows
    [0; B [-(R Y)]x, B, B R (a x (Y - c)) xi], the flow's own unknown s the column g = [ws; B R Rot d], and s is
    eliminated (Schur complement). With ``xi`` all zero the last column is zero (a rigid fit).
    """
    n = d.shape[0]
    if assemble:
        H[:] = 0.0
        rhs[:] = 0.0
    J = np.zeros((4, 7))
    g = np.zeros(4)
    a0, a1, a2 = axis[0], axis[1], axis[2]
    for i in range(n):
        X0, X1, X2 = s[i] * d[i, 0] - centre[0], s[i] * d[i, 1] - centre[1], s[i] * d[i, 2] - centre[2]
        phi = gamma * xi[i]
        cp, sp = np.cos(phi), np.sin(phi)
        # Rodrigues: Rot v = v cos + (a x v) sin + a (a . v)(1 - cos), for v = X - c and for the ray d
        ad = a0 * X0 + a1 * X1 + a2 * X2
        V0 = X0 * cp + (a1 * X2 - a2 * X1) * sp + a0 * ad * (1.0 - cp)
        V1 = X1 * cp + (a2 * X0 - a0 * X2) * sp + a1 * ad * (1.0 - cp)
        V2 = X2 * cp + (a0 * X1 - a1 * X0) * sp + a2 * ad * (1.0 - cp)
        Y0, Y1, Y2 = V0 + centre[0], V1 + centre[1], V2 + centre[2]
        dd = a0 * d[i, 0] + a1 * d[i, 1] + a2 * d[i, 2]
        D0 = d[i, 0] * cp + (a1 * d[i, 2] - a2 * d[i, 1]) * sp + a0 * dd * (1.0 - cp)
        D1 = d[i, 1] * cp + (a2 * d[i, 0] - a0 * d[i, 2]) * sp + a1 * dd * (1.0 - cp)
        D2 = d[i, 2] * cp + (a0 * d[i, 1] - a1 * d[i, 0]) * sp + a2 * dd * (1.0 - cp)
        C0 = (a1 * V2 - a2 * V1) * xi[i]  # d Y / d gamma = (a x (Y - c)) xi
        C1 = (a2 * V0 - a0 * V2) * xi[i]
        C2 = (a0 * V1 - a1 * V0) * xi[i]
        P0 = R[0, 0] * Y0 + R[0, 1] * Y1 + R[0, 2] * Y2  # R Y
        P1 = R[1, 0] * Y0 + R[1, 1] * Y1 + R[1, 2] * Y2
        P2 = R[2, 0] * Y0 + R[2, 1] * Y1 + R[2, 2] * Y2
        e0, e1, e2 = P0 + t[0] - end[i, 0], P1 + t[1] - end[i, 1], P2 + t[2] - end[i, 2]
        Rd0 = R[0, 0] * D0 + R[0, 1] * D1 + R[0, 2] * D2
        Rd1 = R[1, 0] * D0 + R[1, 1] * D1 + R[1, 2] * D2
        Rd2 = R[2, 0] * D0 + R[2, 1] * D1 + R[2, 2] * D2
        RC0 = R[0, 0] * C0 + R[0, 1] * C1 + R[0, 2] * C2
        RC1 = R[1, 0] * C0 + R[1, 1] * C1 + R[1, 2] * C2
        RC2 = R[2, 0] * C0 + R[2, 1] * C1 + R[2, 2] * C2
        r[i, 0] = ws[i] * (s[i] - s_meas[i])
        g[0] = ws[i]
        for j in range(3):
            b0, b1, b2 = B[i, j, 0], B[i, j, 1], B[i, j, 2]
            r[i, j + 1] = b0 * e0 + b1 * e1 + b2 * e2
            g[j + 1] = b0 * Rd0 + b1 * Rd1 + b2 * Rd2
            # b^T (-[P]x): the columns of -[P]x are (0, -P2, P1), (P2, 0, -P0), (-P1, P0, 0)
            J[j + 1, 0] = -b1 * P2 + b2 * P1
            J[j + 1, 1] = b0 * P2 - b2 * P0
            J[j + 1, 2] = -b0 * P1 + b1 * P0
            J[j + 1, 3], J[j + 1, 4], J[j + 1, 5] = b0, b1, b2
            J[j + 1, 6] = b0 * RC0 + b1 * RC1 + b2 * RC2
        ggi = g[0] * g[0] + g[1] * g[1] + g[2] * g[2] + g[3] * g[3]
        gri = g[0] * r[i, 0] + g[1] * r[i, 1] + g[2] * r[i, 2] + g[3] * r[i, 3]
        gg[i], gtr[i] = ggi, gri
        for k in range(7):
            Jtg[i, k] = J[1, k] * g[1] + J[2, k] * g[2] + J[3, k] * g[3]
        if not (assemble and inliers[i]):
            continue
        for k in range(7):
            jr = J[1, k] * r[i, 1] + J[2, k] * r[i, 2] + J[3, k] * r[i, 3]
            rhs[k] += jr - Jtg[i, k] * gri / ggi
            for m in range(7):
                H[k, m] += J[1, k] * J[1, m] + J[2, k] * J[2, m] + J[3, k] * J[3, m] - Jtg[i, k] * Jtg[i, m] / ggi


@njit(cache=True, nogil=True)
def _rotate_by(R, w0, w1, w2, angle):
    """exp([w]x angle) R for unit (w0, w1, w2) (Rodrigues, as ``geometry.axis_angle_matrix``)."""
    c, s = np.cos(angle), np.sin(angle)
    C = 1 - c
    A = np.empty((3, 3))
    A[0, 0], A[0, 1], A[0, 2] = c + w0 * w0 * C, w0 * w1 * C - w2 * s, w0 * w2 * C + w1 * s
    A[1, 0], A[1, 1], A[1, 2] = w1 * w0 * C + w2 * s, c + w1 * w1 * C, w1 * w2 * C - w0 * s
    A[2, 0], A[2, 1], A[2, 2] = w2 * w0 * C - w1 * s, w2 * w1 * C + w0 * s, c + w2 * w2 * C
    return A @ R


@njit(cache=True, nogil=True)
def joint_iterations(d, s, s_meas, R, t, end, B, ws, inliers, axis, centre, xi, k, iterations, inlier_m,
                     inlier_sigma, min_flows, H, rhs, r, Jtg, gtr, gg):
    """The joint fit's Gauss-Newton iterations (:func:`twistcap.twist.estimate.refine_joint`): ``iterations``
    steps for (rotation, translation[, slope]) (``k`` = 6 or 7 unknowns), each flow's s_i updated alongside,
    the inliers re-selected from the residuals after each step; a last pass only re-selects them. ``H`` holds
    the normal matrix of the last step taken. Returns (R, t, inliers, gamma, solved, s), s the fitted distances
    along the start rays."""
    n = d.shape[0]
    s = s.copy()
    inliers = inliers.copy()
    gamma = 0.0
    solved = False
    resid = np.empty(n)
    for it in range(iterations + 1):
        last = it == iterations
        normal_equations(d, s, s_meas, R, t, end, B, ws, inliers, not last, H, rhs, r, Jtg, gtr, gg, axis, centre,
                         xi, gamma)
        if it > 0:
            for i in range(n):
                resid[i] = np.sqrt(r[i, 0] ** 2 + r[i, 1] ** 2 + r[i, 2] ** 2 + r[i, 3] ** 2)
            scale = 1.4826 * np.median(resid[inliers])
            limit = max(inlier_m, inlier_sigma * scale)
            new = resid <= limit
            if new.sum() >= min_flows and not np.array_equal(new, inliers):
                inliers = new
                if not last:
                    normal_equations(d, s, s_meas, R, t, end, B, ws, inliers, True, H, rhs, r, Jtg, gtr, gg, axis,
                                     centre, xi, gamma)
        if last:
            break
        solved = True
        try:
            delta = -np.linalg.solve(np.ascontiguousarray(H[:k, :k]), np.ascontiguousarray(rhs[:k]))
        except Exception:  # singular or not finite: keep the last step's motion
            break
        for i in range(n):
            acc = gtr[i]
            for j in range(k):
                acc += Jtg[i, j] * delta[j]
            s[i] -= acc / gg[i]
        angle = np.sqrt(delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2)
        if angle > 0:
            R = _rotate_by(R, delta[0] / angle, delta[1] / angle, delta[2] / angle, angle)
        t = t + delta[3:6]
        if k == 7:
            gamma += delta[6]
    return R, t, inliers, gamma, solved, s


@njit(cache=True, nogil=True)
def _segment_distance2(x0, x1, x2, a, b):
    ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    s = ((x0 - a[0]) * ab0 + (x1 - a[1]) * ab1 + (x2 - a[2]) * ab2) / (ab0 * ab0 + ab1 * ab1 + ab2 * ab2)
    s = min(max(s, 0.0), 1.0)
    e0, e1, e2 = x0 - a[0] - s * ab0, x1 - a[1] - s * ab1, x2 - a[2] - s * ab2
    return e0 * e0 + e1 * e1 + e2 * e2


@njit(cache=True, nogil=True)
def region_mask(points, u0, u1, v0, v1, a, b, L, limits, others, out):
    """Set ``out[v, u]`` for the pixels of the box whose point passes the link's selection tests (the twin of
    :func:`twistcap.twist.select.link_region_reference`; ``limits``: sphere radius, axis distance, max behind,
    max in front, max lateral, along min, along max (metres), marker exclusion; ``others`` (K, 2, 3) the other
    links' ends)."""
    length = np.sqrt((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2 + (b[2] - a[2]) ** 2)
    x0, x1, x2 = (b[0] - a[0]) / length, (b[1] - a[1]) / length, (b[2] - a[2]) / length
    m0, m1, m2 = 0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2])
    r2, dmax2 = limits[0] * limits[0], limits[1] * limits[1]
    excl2 = limits[7] * limits[7]
    for v in range(v0, v1):
        for u in range(u0, u1):
            p0, p1, p2 = float(points[v, u, 0]), float(points[v, u, 1]), float(points[v, u, 2])
            if not p2 == p2:
                continue
            if (p0 - m0) ** 2 + (p1 - m1) ** 2 + (p2 - m2) ** 2 > r2:
                continue
            q0, q1, q2 = p0 - a[0], p1 - a[1], p2 - a[2]
            along = q0 * x0 + q1 * x1 + q2 * x2
            if along < limits[5] or along > limits[6]:
                continue
            w0, w1, w2 = q0 - along * x0, q1 - along * x1, q2 - along * x2
            if w0 * w0 + w1 * w1 + w2 * w2 > dmax2:
                continue
            behind = w0 * L[0, 2] + w1 * L[1, 2] + w2 * L[2, 2]
            lateral = w0 * L[0, 1] + w1 * L[1, 1] + w2 * L[2, 1]
            if behind > limits[2] or behind < -limits[3] or abs(lateral) > limits[4]:
                continue
            if q0 * q0 + q1 * q1 + q2 * q2 <= excl2:
                continue
            if (p0 - b[0]) ** 2 + (p1 - b[1]) ** 2 + (p2 - b[2]) ** 2 <= excl2:
                continue
            own = _segment_distance2(p0, p1, p2, a, b)
            nearer = False
            for k in range(others.shape[0]):
                if _segment_distance2(p0, p1, p2, others[k, 0], others[k, 1]) < own:
                    nearer = True
                    break
            if not nearer:
                out[v, u] = True


@njit(cache=True, nogil=True)
def _kabsch(P, Q, mask):
    """Rigid (R, t) minimising sum |R p + t - q|^2 over the rows where ``mask`` (Kabsch)."""
    pc = np.zeros(3)
    qc = np.zeros(3)
    m = 0
    for i in range(P.shape[0]):
        if mask[i]:
            for k in range(3):
                pc[k] += P[i, k]
                qc[k] += Q[i, k]
            m += 1
    pc /= max(m, 1)
    qc /= max(m, 1)
    H = np.zeros((3, 3))
    for i in range(P.shape[0]):
        if mask[i]:
            for a in range(3):
                for b in range(3):
                    H[a, b] += (P[i, a] - pc[a]) * (Q[i, b] - qc[b])
    U, _, Vt = np.linalg.svd(H)
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:
        D = np.eye(3)
        D[2, 2] = -1.0
        R = Vt.T @ D @ U.T
    return R, qc - R @ pc


@njit(cache=True, nogil=True)
def _residuals(P, Q, R, t, out):
    for i in range(P.shape[0]):
        s = 0.0
        for a in range(3):
            e = R[a, 0] * P[i, 0] + R[a, 1] * P[i, 1] + R[a, 2] * P[i, 2] + t[a] - Q[i, a]
            s += e * e
        out[i] = np.sqrt(s)


@njit(cache=True, nogil=True)
def robust_rigid(start, end, triples, probe, threshold, inlier_m, inlier_sigma, min_flows):
    """Twin of :func:`twistcap.twist.estimate.robust_rigid`: RANSAC over the given triples, then Kabsch on
    re-selected inliers. Returns (R, t, inliers)."""
    n = start.shape[0]
    best_count = -1
    best_R = np.eye(3)
    best_t = np.zeros(3)
    sel = np.zeros(n, dtype=np.bool_)
    for h in range(triples.shape[0]):
        sel[:] = False
        for k in range(3):
            sel[triples[h, k]] = True
        # A triple with a repeated flow has fewer than three points: Kabsch on what is there, as the twin does.
        P3 = np.empty((3, 3))
        Q3 = np.empty((3, 3))
        for k in range(3):
            for a in range(3):
                P3[k, a] = start[triples[h, k], a]
                Q3[k, a] = end[triples[h, k], a]
        R, t = _kabsch(P3, Q3, np.ones(3, dtype=np.bool_))
        count = 0
        for j in range(probe.shape[0]):
            i = probe[j]
            s = 0.0
            for a in range(3):
                e = R[a, 0] * start[i, 0] + R[a, 1] * start[i, 1] + R[a, 2] * start[i, 2] + t[a] - end[i, a]
                s += e * e
            if np.sqrt(s) <= threshold:
                count += 1
        if count > best_count:
            best_count, best_R, best_t = count, R, t
    resid = np.empty(n)
    _residuals(start, end, best_R, best_t, resid)
    inliers = resid <= threshold
    if inliers.sum() < min_flows:
        inliers[:] = True
    for _ in range(3):
        R, t = _kabsch(start, end, inliers)
        _residuals(start, end, R, t, resid)
        scale = 1.4826 * np.median(resid[inliers])
        new = resid <= max(inlier_m, inlier_sigma * scale)
        if new.sum() < min_flows:
            break
        same = True
        for i in range(n):
            if new[i] != inliers[i]:
                same = False
                break
        if same:
            break
        inliers = new
    R, t = _kabsch(start, end, inliers)
    return R, t, inliers


@njit(cache=True, nogil=True)
def normal_line_peak(P, N, radii, cell):
    """The best-supported point where the 2-D normal lines of ``P`` (N, 2) along unit ``N`` (N, 2) meet: each point
    votes at P - r N for every radius in ``radii``, into square cells of ``cell``; the 3x3 block of cells with the
    most votes wins. Returns its centre (2,). Twin of the vote in :func:`twistcap.twist.select.limb_surface`."""
    n, m = P.shape[0], radii.shape[0]
    lo0 = lo1 = np.inf
    hi0 = hi1 = -np.inf
    for i in range(n):
        for k in range(m):
            x, y = P[i, 0] - radii[k] * N[i, 0], P[i, 1] - radii[k] * N[i, 1]
            lo0, lo1, hi0, hi1 = min(lo0, x), min(lo1, y), max(hi0, x), max(hi1, y)
    s0 = int(np.floor((hi0 - lo0) / cell)) + 1
    s1 = int(np.floor((hi1 - lo1) / cell)) + 1
    grid = np.zeros((s0, s1))
    for i in range(n):
        for k in range(m):
            a = int(np.floor((P[i, 0] - radii[k] * N[i, 0] - lo0) / cell))
            b = int(np.floor((P[i, 1] - radii[k] * N[i, 1] - lo1) / cell))
            grid[a, b] += 1.0
    best, ba, bb = -1.0, 0, 0
    for a in range(s0):
        for b in range(s1):
            acc = 0.0
            for da in range(-1, 2):
                for db in range(-1, 2):
                    if 0 <= a + da < s0 and 0 <= b + db < s1:
                        acc += grid[a + da, b + db]
            if acc > best:
                best, ba, bb = acc, a, b
    out = np.empty(2)
    out[0], out[1] = lo0 + (ba + 0.5) * cell, lo1 + (bb + 0.5) * cell
    return out
