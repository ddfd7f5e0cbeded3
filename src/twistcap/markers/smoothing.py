"""Temporal filtering of a marker's distance along its viewing ray.

A marker's direction comes from its blob's image centroid (precise: colours, not depths); its distance along that
ray from the blob's depths, which a window-matching sensor makes noisy and correlated over the whole blob (1.0-1.9
mm per frame on the synthetic markers at 1.2-1.5 m, against 0.2 mm across the ray). Depth changes smoothly with
time, so a constant-velocity Kalman filter on the distance averages that noise out. How fast the marker may
accelerate is not known in advance (a walking arm, a tennis serve), so a bank of filters runs with process noises
from 1e-8 to 1e-3 (m/frame^2)^2 and the one whose innovations are likeliest is used: adaptive, with no setting
for the user to tune. The measurement noise is read off the track itself (second differences of a smooth signal
are mostly noise).

:class:`DepthFilter` is the causal filter the tracker runs on every frame (live capture reports it);
:func:`smooth_depths` is the two-way (Rauch-Tung-Striebel) smoother that ``run`` applies to a whole recording,
with a process noise of each sample's own: the bank weighed by the innovations on both sides of it.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

PROCESS_NOISES = 10.0 ** np.arange(-8.0, -2.5, 1.0)  # (m / frame^2)^2 per frame: the bank
# The two-way smoother weighs its models sample by sample, so it can also hold models for what no filter that
# picks one model at a time should follow (a real recording's fastest swings and glitches).
SMOOTHER_PROCESS_NOISES = 10.0 ** np.arange(-8.0, -0.5, 1.0)
MODEL_SWITCH_PROBABILITY = 0.002  # per sample: how often the two-way smoother's model may change
MIN_SIGMA_M = 2e-4  # measurement noise floor (the track's own estimate can be near zero on noise-free data)


def measurement_variance(z: np.ndarray) -> float:
    """Noise variance of a (mostly) smooth series from its second differences (robust: median absolute value).
    For white noise of variance r, a second difference has variance 6 r."""
    d2 = np.diff(z[np.isfinite(z)], 2) if np.isfinite(z).sum() > 3 else np.zeros(0)
    if len(d2) < 3:
        return MIN_SIGMA_M ** 2
    return max((1.4826 * float(np.median(np.abs(d2)))) ** 2 / 6.0, MIN_SIGMA_M ** 2)


def _predict(x: np.ndarray, P: np.ndarray, q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity prediction for a bank: x (K, 2), P (K, 2, 2), q (K,)."""
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = np.array([[dt ** 4 / 4.0, dt ** 3 / 2.0], [dt ** 3 / 2.0, dt ** 2]])
    return x @ F.T, F @ P @ F.T + q[:, None, None] * Q


class DepthFilter:
    """Causal adaptive filter of one marker's distance along its ray (see the module docstring).

    ``memory`` (frames) sets how far back the innovations that pick the model reach, and how many measurements
    the noise estimate uses.
    """

    def __init__(self, memory: int = 30) -> None:
        self.memory = memory
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None  # (K, 2) distance and its rate per frame, for each process noise
        self.P: np.ndarray | None = None
        self.score = np.zeros(len(PROCESS_NOISES))  # running log-likelihood of each model
        self.recent = np.empty(self.memory)  # ring buffer of the last measurements ...
        self.seen = 0  # ... of which this many are filled
        self.second: deque = deque(maxlen=self.memory)  # |second differences| of consecutive measurements
        self.last_dt = 1.0

    def update(self, z: float, dt: float = 1.0) -> float:
        """Filter a new measured distance ``z`` (metres) ``dt`` frames after the previous one; the estimate."""
        # The noise estimate uses evenly spaced triples only: across dropped frames a second difference also
        # holds the motion's acceleration times the gap squared.
        if self.seen >= 2 and abs(dt - 1.0) < 0.25 and abs(self.last_dt - 1.0) < 0.25:
            a, b = self.recent[(self.seen - 2) % self.memory], self.recent[(self.seen - 1) % self.memory]
            self.second.append(abs(z - 2.0 * b + a))
        self.last_dt = dt
        self.recent[self.seen % self.memory] = z
        self.seen += 1
        r = MIN_SIGMA_M ** 2 if len(self.second) < 3 else \
            max((1.4826 * float(np.median(self.second))) ** 2 / 6.0, MIN_SIGMA_M ** 2)
        if self.x is None:
            self.x = np.tile([z, 0.0], (len(PROCESS_NOISES), 1))
            self.P = np.tile(np.diag([r, 1e-4]), (len(PROCESS_NOISES), 1, 1))
            return z
        x, P = _predict(self.x, self.P, PROCESS_NOISES, dt)
        S = P[:, 0, 0] + r
        v = z - x[:, 0]
        forget = math.exp(-1.0 / self.memory)
        self.score = forget * self.score - 0.5 * (np.log(S) + v * v / S)
        K = P[:, :, 0] / S[:, None]
        self.x = x + K * v[:, None]
        self.P = P - K[:, :, None] * P[:, None, 0, :]
        return float(self.x[int(np.argmax(self.score)), 0])


def smooth_depths(z: np.ndarray, dt: np.ndarray | None = None) -> np.ndarray:
    """Two-way smoothed distances (T,) of one marker; NaN stays NaN (a gap splits the track: nothing is invented
    inside it, nothing leaks across it). ``dt`` (T,) frames since the previous sample (default 1)."""
    z = np.asarray(z, dtype=np.float64)
    dt = np.ones(len(z)) if dt is None else np.asarray(dt, dtype=np.float64)
    out = np.full(len(z), np.nan)
    finite = np.isfinite(z)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(int), [0]])))
    for start, stop in zip(edges[::2], edges[1::2]):
        out[start:stop] = _smooth_segment(z[start:stop], dt[start:stop])
    return out


def _smooth_segment(z: np.ndarray, dt: np.ndarray) -> np.ndarray:
    n = len(z)
    if n < 4:
        return z.copy()
    r = measurement_variance(z)
    bank = SMOOTHER_PROCESS_NOISES
    # 1. The bank of filters, forward: how likely each process noise makes each sample (its innovation).
    loglik = np.zeros((n, len(bank)))
    x = np.tile([z[0], 0.0], (len(bank), 1))
    P = np.tile(np.diag([r, 1e-4]), (len(bank), 1, 1))
    for k in range(1, n):
        x, P = _predict(x, P, bank, dt[k])
        S = P[:, 0, 0] + r
        v = z[k] - x[:, 0]
        loglik[k] = -0.5 * (np.log(S) + v * v / S)
        gain = P[:, :, 0] / S[:, None]
        x = x + gain * v[:, None]
        P = P - gain[:, :, None] * P[:, None, 0, :]
    # 2. Each sample's process noise: the bank's, weighed by the innovations before and after it, the model free
    #    to change now and then (a hidden Markov chain over the bank). One process noise for a whole track is too
    #    stiff for a serve's swing and too loose for the still phases around it.
    q = np.exp(_model_posterior(loglik, MODEL_SWITCH_PROBABILITY) @ np.log(bank))
    # 3. One filter with that process noise, smoothed back (Rauch-Tung-Striebel). Smoothing each model of the bank
    #    and mixing the results would carry a swing back into the still frames before it through the stiff models.
    xs, Ps = np.empty((n, 2)), np.empty((n, 2, 2))
    xp, Pp = np.empty((n, 2)), np.empty((n, 2, 2))
    x, P = np.array([z[0], 0.0]), np.diag([r, 1e-4])
    xs[0], Ps[0], xp[0], Pp[0] = x, P, x, P
    for k in range(1, n):
        xk, Pk = _predict(x[None], P[None], q[k:k + 1], dt[k])
        x, P = xk[0], Pk[0]
        xp[k], Pp[k] = x, P
        gain = P[:, 0] / (P[0, 0] + r)
        x = x + gain * (z[k] - x[0])
        P = P - gain[:, None] * P[0][None, :]
        xs[k], Ps[k] = x, P
    out = np.empty(n)
    state = xs[-1]
    out[-1] = state[0]
    for k in range(n - 2, -1, -1):
        F = np.array([[1.0, dt[k + 1]], [0.0, 1.0]])
        C = Ps[k] @ F.T @ np.linalg.inv(Pp[k + 1])
        state = xs[k] + C @ (state - xp[k + 1])
        out[k] = state[0]
    return out


def _model_posterior(loglik: np.ndarray, switch: float) -> np.ndarray:
    """Posterior (T, K) of each of K models at each sample, given each model's log-likelihood of each sample
    (T, K), when the model changes to any other with probability ``switch`` per sample (forward-backward)."""
    n, k = loglik.shape
    transition = np.full((k, k), switch / max(k - 1, 1))
    np.fill_diagonal(transition, 1.0 - switch)

    def step(log_p: np.ndarray) -> np.ndarray:  # log of sum_j p_j T_ji, stably
        m = log_p.max()
        return m + np.log(np.exp(log_p - m) @ transition)

    forward = np.empty((n, k))
    forward[0] = loglik[0] - math.log(k)
    for t in range(1, n):
        forward[t] = loglik[t] + step(forward[t - 1])
        forward[t] -= forward[t].max()
    backward = np.zeros((n, k))
    for t in range(n - 2, -1, -1):
        backward[t] = step(backward[t + 1] + loglik[t + 1])
        backward[t] -= backward[t].max()
    log_post = forward + backward
    post = np.exp(log_post - log_post.max(axis=1, keepdims=True))
    return post / post.sum(axis=1, keepdims=True)


def smooth_trajectories(positions: np.ndarray, times_s: np.ndarray | None = None, fps: float | None = None
                        ) -> np.ndarray:
    """Markers (T, N, 3) (camera frame, NaN when lost) with each one's distance along its ray smoothed two ways
    (:func:`smooth_depths`); the directions are kept."""
    positions = np.asarray(positions, dtype=np.float64)
    dt = None
    if times_s is not None and fps:
        dt = np.concatenate([[1.0], np.maximum(np.diff(times_s) * fps, 1e-3)])
    out = positions.copy()
    for k in range(positions.shape[1]):
        distance = np.linalg.norm(positions[:, k], axis=1)
        smoothed = smooth_depths(distance, dt)
        out[:, k] = positions[:, k] * (smoothed / distance)[:, None]
    return out


__all__ = ["DepthFilter", "PROCESS_NOISES", "measurement_variance", "smooth_depths", "smooth_trajectories"]
