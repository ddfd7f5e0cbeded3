"""Settings and small helpers shared by the numba kernels."""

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
