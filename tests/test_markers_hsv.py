"""HSV ranges: hue wrap-around and bounded adaptation."""

import cv2
import numpy as np

from twistcap.markers.hsv import adapt_center, adapted_bounds, mean_hsv, range_bounds, range_center, threshold


def test_red_range_wraps():
    c, h = range_center((170, 120, 60), (10, 255, 255))
    assert c[0] == 0.0 and h[0] == 10.0
    low, high, wraps = range_bounds(c, h)
    assert wraps and low[0] == 170 and high[0] == 10
    hsv = np.array([[[175, 200, 200], [5, 200, 200], [20, 200, 200], [0, 50, 200]]], np.uint8)
    assert list(threshold(hsv, low, high, wraps)[0]) == [255, 255, 0, 0]


def test_mean_hue_is_circular():
    pixels = np.array([[178, 100, 100], [2, 100, 100]], np.uint8)
    assert mean_hsv(pixels, 0.0)[0] == 0.0  # not 90


def test_adaptation_follows_lighting_but_is_bounded():
    initial = np.array([27.0, 187.5, 157.5])
    shift = np.array([6.0, 50.0, 70.0])
    c = initial.copy()
    for _ in range(20):  # the scene darkens: the V seen drops to 60
        c = adapt_center(c, np.array([27.0, 187.0, 60.0]), initial, 0.5, shift)
    assert c[2] == initial[2] - 70.0  # followed down to the bound, no further
    c = adapt_center(initial, np.array([100.0, 187.5, 157.5]), initial, 1.0, shift)
    assert c[0] == 33.0  # hue may not walk onto another colour


def test_adapted_bounds_widen_saturation_and_value_but_never_narrow_them():
    initial, half = range_center((17, 130, 60), (37, 255, 255))
    low0, high0, _ = range_bounds(initial, half)
    brighter = initial + np.array([4.0, 40.0, 60.0])  # re-centred on a bright, saturated blob
    low, high, _ = adapted_bounds(brighter, half, initial)
    assert list(low[1:]) == list(low0[1:]) and list(high[1:]) == [255, 255]  # its darker side still inside
    assert (low[0], high[0]) == (21, 41)  # hue follows
    darker = initial - np.array([0.0, 40.0, 60.0])
    low, high, _ = adapted_bounds(darker, half, initial)
    assert list(low[1:]) == [90, 0] and list(high[1:]) == [255, 255]  # widened down, the top kept


def test_threshold_matches_opencv_inrange_without_wrap(rng):
    hsv = cv2.cvtColor(rng.integers(0, 256, (20, 20, 3), dtype=np.uint8), cv2.COLOR_RGB2HSV)
    low, high, wraps = range_bounds(*range_center((20, 50, 50), (40, 255, 255)))
    assert not wraps
    assert np.array_equal(threshold(hsv, low, high, wraps), cv2.inRange(hsv, low, high))
