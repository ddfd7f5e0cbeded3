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


# Moment sums for the small least-squares fits, carried as tuples: a tuple stays in registers, where sums gathered
# into a small array cost the kernels about 10 % of `run`'s speed.


@njit(cache=True, nogil=True, inline="always")
def add_moments3(m, a, b, c):
    """``m`` = (sums of a, b, c, aa, ab, ac, bb, bc, cc) with one more sample (a, b, c) added."""
    return (m[0] + a, m[1] + b, m[2] + c, m[3] + a * a, m[4] + a * b, m[5] + a * c, m[6] + b * b, m[7] + b * c,
            m[8] + c * c)


@njit(cache=True, nogil=True, inline="always")
def add_moments4(m, a, b, c, d):
    """``m`` = (sums of a, b, c, d, aa, ab, ac, ad, bb, bc, bd, cc, cd, dd) with one more sample added."""
    return (m[0] + a, m[1] + b, m[2] + c, m[3] + d, m[4] + a * a, m[5] + a * b, m[6] + a * c, m[7] + a * d,
            m[8] + b * b, m[9] + b * c, m[10] + b * d, m[11] + c * c, m[12] + c * d, m[13] + d * d)


@njit(cache=True, nogil=True, inline="always")
def add_quadric_moments(m, x, y, h):
    """``m`` = (sums of 1, x, y, x^2, xy, y^2, x^3, x^2 y, x y^2, y^3, x^4, x^3 y, x^2 y^2, x y^3, y^4, and of h times
    1, x, y, x^2, xy, y^2) with one more sample added: the normal equations of a quadratic surface h(x, y)."""
    xx, xy, yy = x * x, x * y, y * y
    return (m[0] + 1.0, m[1] + x, m[2] + y, m[3] + xx, m[4] + xy, m[5] + yy, m[6] + xx * x, m[7] + xx * y,
            m[8] + x * yy, m[9] + yy * y, m[10] + xx * xx, m[11] + xx * xy, m[12] + xx * yy, m[13] + xy * yy,
            m[14] + yy * yy, m[15] + h, m[16] + h * x, m[17] + h * y, m[18] + h * xx, m[19] + h * xy, m[20] + h * yy)
