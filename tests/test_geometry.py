"""The twist definition and rotation helpers."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twistcap.geometry import (axis_angle_matrix, minimal_rotation, normalize, signed_angle, swing_twist_angle,
                               transport, twist_increments)

unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 0.2).map(lambda v: np.asarray(v) / np.linalg.norm(v))


@settings(max_examples=50, deadline=None)
@given(a=unit, b=unit)
def test_minimal_rotation_maps_a_to_b_and_fixes_their_normal(a, b):
    R = minimal_rotation(a, b)
    assert np.allclose(R @ a, b, atol=1e-9)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    n = np.cross(a, b)
    if np.linalg.norm(n) > 1e-6:
        assert np.allclose(R @ n, n, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(a=unit, b=unit, angle=st.floats(-3.0, 3.0))
def test_one_vector_gives_what_the_batched_helpers_give(a, b, angle):
    # A single 3-vector takes a scalar path (per-frame speed); it must agree with the array path.
    np.testing.assert_array_equal(normalize(3.0 * a), normalize((3.0 * a)[None])[0])
    np.testing.assert_allclose(minimal_rotation(a, b), minimal_rotation(a[None], b[None])[0], atol=1e-14)
    np.testing.assert_allclose(axis_angle_matrix(a, angle), axis_angle_matrix(a[None], np.array([angle]))[0],
                               atol=1e-15)


def test_one_vector_edge_cases():
    assert np.isnan(normalize(np.zeros(3))).all()
    x = np.array([1.0, 0.0, 0.0])
    half_turn = minimal_rotation(x, -x)  # antiparallel: a half turn about some perpendicular axis
    np.testing.assert_allclose(half_turn @ x, -x, atol=1e-12)
    np.testing.assert_allclose(half_turn, minimal_rotation(x[None], -x[None])[0], atol=1e-15)
    np.testing.assert_allclose(minimal_rotation(x, x), np.eye(3), atol=1e-15)


def test_signed_angle_right_hand_rule():
    assert signed_angle(np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])) == pytest.approx(np.pi / 2)
    assert signed_angle(np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, -1.0])) == pytest.approx(-np.pi / 2)


def test_transported_reference_has_zero_twist_while_axis_swings():
    t = np.linspace(0, 3, 90)
    axes = normalize(np.stack([np.cos(0.7 * np.sin(t)), np.sin(0.7 * np.sin(t)), 0.3 * np.cos(2 * t)], -1))
    refs = transport(axes, np.array([0.0, 0.0, 1.0]))
    assert np.allclose(np.sum(refs * axes, axis=1), 0, atol=1e-9)
    assert np.abs(twist_increments(axes, refs)).max() < 1e-9


def test_twist_increments_sum_to_the_applied_rotation():
    t = np.linspace(0, 2, 60)
    axes = normalize(np.stack([np.ones_like(t), 0.4 * np.sin(2 * t), 0.2 * t], -1))
    carried = transport(axes, np.array([0.0, 1.0, 0.0]))
    twist = np.radians(50) * np.sin(3 * t)
    refs = np.einsum("tij,tj->ti", axis_angle_matrix(axes, twist), carried)
    inc = twist_increments(axes, refs)
    assert np.allclose(np.cumsum(inc), twist - twist[0], atol=1e-9)


def test_swing_twist_angle_matches_definition():
    rng = np.random.default_rng(3)
    a = normalize(rng.normal(size=3))
    b = normalize(a + 0.2 * rng.normal(size=3))
    theta = 0.3
    R = axis_angle_matrix(b, theta) @ minimal_rotation(a, b)
    assert swing_twist_angle(R, a) == pytest.approx(theta, abs=1e-9)
