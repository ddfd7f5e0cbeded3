"""numba kernel of the flows' neighbour coherence check (a flow that disagrees with its neighbours' median is
rejected), twin of the NumPy reference in :mod:`twistcap.flow.match` (tests/test_flow.py)."""

from __future__ import annotations

import numpy as np
from numba import njit

@njit(cache=True, nogil=True)
def neighbour_median_residuals(points, vectors, k, out):
    """For each of the (N, 3) ``points``: the distance of its (N, 2) ``vector`` from the median (per component)
    of the vectors of its ``k`` nearest other points (brute force with a running top-k: a link has a few hundred
    flows)."""
    n = points.shape[0]
    best_d = np.empty(k)
    best_j = np.empty(k, dtype=np.int64)
    comp = np.empty(k)
    for i in range(n):
        best_d[:] = np.inf
        best_j[:] = -1
        for j in range(n):
            if j == i:
                continue
            e0, e1, e2 = points[j, 0] - points[i, 0], points[j, 1] - points[i, 1], points[j, 2] - points[i, 2]
            d = e0 * e0 + e1 * e1 + e2 * e2
            if d < best_d[k - 1]:
                m = k - 1
                while m > 0 and best_d[m - 1] > d:  # insertion into the sorted top-k
                    best_d[m] = best_d[m - 1]
                    best_j[m] = best_j[m - 1]
                    m -= 1
                best_d[m] = d
                best_j[m] = j
        r = 0.0
        for c in range(2):
            for m in range(k):
                comp[m] = vectors[best_j[m], c]
            comp.sort()
            med = comp[k // 2] if k % 2 else 0.5 * (comp[k // 2 - 1] + comp[k // 2])
            e = vectors[i, c] - med
            r += e * e
        out[i] = np.sqrt(r)
