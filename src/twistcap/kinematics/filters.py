"""Zero-lag low-pass filtering of trajectories with gaps."""

from __future__ import annotations

import numpy as np

from ..errors import InputError, ShapeError


def lowpass(trajectories: np.ndarray, fps: float, cutoff_hz: float, *, order: int = 2) -> np.ndarray:
    """Butterworth low-pass, run forwards and backwards (no lag), on each run of valid samples.

    Parameters
    ----------
    trajectories : (T, N, 3) or (T,) float, NaN missing
    fps : float
        Sampling rate (frames per second).
    cutoff_hz : float
        Must be below fps / 2. Runs shorter than the filter's padding are left as they are.
    """
    from scipy.signal import butter, filtfilt

    x = np.asarray(trajectories, dtype=np.float64)
    if not 0 < cutoff_hz < fps / 2:
        raise InputError(f"cutoff {cutoff_hz} Hz must be between 0 and half the frame rate ({fps / 2:g} Hz)")
    flat = x.reshape(len(x), -1)
    out = flat.copy()
    b, a = butter(order, cutoff_hz / (0.5 * fps))
    pad = 3 * max(len(a), len(b))
    for c in range(flat.shape[1]):
        valid = np.isfinite(flat[:, c])
        if not valid.any():
            continue
        edges = np.diff(np.concatenate([[0], valid.astype(int), [0]]))
        for s, e in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]):
            if e - s > pad:
                out[s:e, c] = filtfilt(b, a, flat[s:e, c])
    if x.ndim not in (1, 3):
        raise ShapeError("trajectories", "(T,) or (T, N, 3)", x.shape)
    return out.reshape(x.shape)
