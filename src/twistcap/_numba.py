"""Settings and small helpers shared by the numba kernels."""

import math

from numba import njit

#: Fast-math without the no-NaN / no-inf assumptions: the kernels test for NaN (invalid depth).
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@njit(cache=True, nogil=True, inline="always")  # inlined: compiled with its caller's fast-math flags
def symmetric_adjugate3(a00, a01, a02, a11, a12, a22):
    """Adjugate (c00, c01, c02, c11, c12, c22) and determinant of the symmetric 3x3 matrix with upper triangle
    a: the inverse is the adjugate over the determinant, for 3x3 solves without a LAPACK call."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return c00, c01, c02, c11, c12, c22, a00 * c00 + a01 * c01 + a02 * c02


@njit(cache=True, nogil=True, inline="always")
def solve_spd(M, r, n, out, L, y):
    """Solve the symmetric positive (semi)definite n x n system M out = r, upper triangle of M filled (Cholesky,
    with a tiny ridge; ``L`` (n, n) and ``y`` (n,) are scratch): np.linalg.solve costs more than a small fit."""
    for i in range(n):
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
    for i in range(n):
        acc = r[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * out[k]
        out[i] = acc / L[i, i]
