"""HSV ranges with hue wrap-around, and their adaptation to the colour actually seen."""

from __future__ import annotations

import math

import cv2
import numpy as np


def range_center(low: tuple[int, int, int], high: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-width (H, S, V) of an OpenCV HSV range; hue wraps when low H > high H."""
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    center = (lo + hi) / 2.0
    half = (hi - lo) / 2.0
    if lo[0] > hi[0]:  # e.g. red: 170..10 is 20 hues wide centred on 0
        width = hi[0] + 180.0 - lo[0]
        center[0] = (lo[0] + width / 2.0) % 180.0
        half[0] = width / 2.0
    return center, half


def range_bounds(center: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """uint8 (low, high) for ``cv2.inRange`` and whether hue wraps."""
    (ch, cs, cv), (hh, hs, hv) = center.tolist(), half.tolist()
    h_lo = math.floor(ch - hh) % 180
    h_hi = math.ceil(ch + hh) % 180
    s_lo, v_lo = (min(255, max(0, math.floor(c - h))) for c, h in ((cs, hs), (cv, hv)))
    s_hi, v_hi = (min(255, max(0, math.ceil(c + h))) for c, h in ((cs, hs), (cv, hv)))
    low = np.array([h_lo, s_lo, v_lo], dtype=np.uint8)
    high = np.array([h_hi, s_hi, v_hi], dtype=np.uint8)
    return low, high, h_lo > h_hi


def adapted_bounds(center: np.ndarray, half: np.ndarray, initial: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """:func:`range_bounds` of the adapted range ``center`` +- ``half``, its saturation and value never narrower
    than those of the configured range (centred on ``initial``): a lit sphere's pixels span a wide range of
    brightness, and a range re-centred on their mean cut off its brightest or darkest side and moved the blob's
    centroid. Hue, the marker's identity, moves with the light."""
    low, high, wraps = range_bounds(center, half)
    low0, high0, _ = range_bounds(initial, half)
    low[1:] = np.minimum(low[1:], low0[1:])
    high[1:] = np.maximum(high[1:], high0[1:])
    return low, high, wraps


def threshold(hsv: np.ndarray, low: np.ndarray, high: np.ndarray, wraps: bool) -> np.ndarray:
    """(H, W) uint8 mask (255 inside the range)."""
    if not wraps:
        return cv2.inRange(hsv, low, high)
    upper = cv2.inRange(hsv, low, np.array([179, high[1], high[2]], dtype=np.uint8))
    lower = cv2.inRange(hsv, np.array([0, low[1], low[2]], dtype=np.uint8), high)
    return cv2.bitwise_or(upper, lower)


def mean_hsv(pixels: np.ndarray, hue_reference: float) -> np.ndarray:
    """Mean of (N, 3) uint8 HSV pixels; the hue mean is circular, taken around ``hue_reference``."""
    p = pixels.astype(np.float64)
    dh = (p[:, 0] - hue_reference + 90.0) % 180.0 - 90.0
    return np.array([(hue_reference + dh.mean()) % 180.0, p[:, 1].mean(), p[:, 2].mean()])


def adapt_center(center: np.ndarray, observed: np.ndarray, initial: np.ndarray, rate: float,
                 max_shift: np.ndarray) -> np.ndarray:
    """Move the range centre ``rate`` of the way to the observed mean, never beyond ``initial +- max_shift``.

    The paper re-centres the threshold on the detected region so that a lighting change does not lose
    the marker; the bound keeps a slow drift from walking the range onto another colour.
    """
    out = []
    for i, (c, o, c0, m) in enumerate(zip(center.tolist(), observed.tolist(), initial.tolist(), max_shift.tolist())):
        d = o - c
        if i == 0:
            d = (d + 90.0) % 180.0 - 90.0
        off = c + rate * d - c0
        if i == 0:
            off = (off + 90.0) % 180.0 - 90.0
        off = min(m, max(-m, off))
        out.append((c0 + off) % 180.0 if i == 0 else c0 + off)
    return np.array(out)
