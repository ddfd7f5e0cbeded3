"""Gap filling of marker trajectories."""

from __future__ import annotations

import numpy as np

from ..errors import ShapeError


def fill_gaps(trajectories: np.ndarray, *, max_gap: int = 10, method: str = "cubic") -> np.ndarray:
    """Fill gaps of at most ``max_gap`` missing samples per marker; longer gaps stay NaN.

    Parameters
    ----------
    trajectories : (T, N, 3) float
        NaN for missing samples (a sample is missing when any coordinate is NaN).
    method : "linear" or "cubic"
        Cubic uses a spline through the valid samples (needs 4), falling back to linear.

    Returns
    -------
    (T, N, 3) float64, a new array. Gaps at the start or end are never extrapolated.

    >>> x = np.array([[[0.0, 0, 0]], [[np.nan, 0, 0]], [[2.0, 0, 0]]])
    >>> float(fill_gaps(x, method="linear")[1, 0, 0])
    1.0
    """
    x = np.asarray(trajectories, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ShapeError("trajectories", "(T, N, 3)", x.shape)
    out = x.copy()
    for k in range(x.shape[1]):
        valid = np.isfinite(x[:, k]).all(axis=1)
        if valid.sum() < 2 or valid.all():
            continue
        idx = np.nonzero(valid)[0]
        missing = np.nonzero(~valid)[0]
        # only interior gaps no longer than max_gap are filled
        fill = []
        runs = np.split(missing, np.nonzero(np.diff(missing) > 1)[0] + 1)
        for run in runs:
            if run[0] > idx[0] and run[-1] < idx[-1] and len(run) <= max_gap:
                fill.extend(run)
        if not fill:
            continue
        fill = np.asarray(fill)
        if method == "cubic" and valid.sum() >= 4:
            from scipy.interpolate import CubicSpline

            out[fill, k] = CubicSpline(idx, x[idx, k], axis=0)(fill)
        else:
            for c in range(3):
                out[fill, k, c] = np.interp(fill, idx, x[idx, k, c])
    return out
