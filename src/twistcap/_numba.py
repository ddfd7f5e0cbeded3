"""Settings shared by the numba kernels."""

#: Fast-math without the no-NaN / no-inf assumptions: the kernels test for NaN (invalid depth).
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
