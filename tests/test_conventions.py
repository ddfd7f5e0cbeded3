"""Convention pins: pixel centres, the optical axis, axis directions and units (docs/conventions.md)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twistcap import CameraModel, ShapeError
from twistcap.calib import depth_to_points, points_to_depth, project, unproject

CAM = CameraModel(640, 480, 525.0, 520.0, 319.5, 239.5, depth_scale=5000.0)
DISTORTED = CameraModel(640, 480, 520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172), 5000.0)


def test_point_on_optical_axis_projects_to_principal_point():
    assert np.allclose(project(np.array([0.0, 0.0, 2.0]), CAM), [319.5, 239.5])


def test_axes_x_right_y_down_z_forward():
    # A point to the right of and below the axis lands right of and below (cx, cy).
    u, v = project(np.array([0.1, 0.05, 1.0]), CAM)
    assert u == pytest.approx(319.5 + 52.5) and v == pytest.approx(239.5 + 26.0)


def test_integer_pixel_is_pixel_centre():
    # Pixel (0, 0) is the centre of the top-left pixel: its ray has x = (0 - cx) / fx exactly.
    points = depth_to_points(np.full((480, 640), 5000, np.uint16), CAM)  # 1 m everywhere
    assert points[0, 0, 0] == pytest.approx(-319.5 / 525.0, abs=1e-6)
    assert points[0, 0, 1] == pytest.approx(-239.5 / 520.0, abs=1e-6)
    assert points[0, 0, 2] == pytest.approx(1.0)
    # Row index is v (image y), column index is u (image x): a transposed grid would fail here.
    assert points[10, 300, 0] == pytest.approx((300 - 319.5) / 525.0, abs=1e-6)
    assert points[10, 300, 1] == pytest.approx((10 - 239.5) / 520.0, abs=1e-6)


def test_depth_scale_and_invalid_depth_is_nan():
    depth = np.zeros((480, 640), np.uint16)
    depth[5, 7] = 7500
    points = depth_to_points(depth, CAM)
    assert points.dtype == np.float32 and points.shape == (480, 640, 3)
    assert points[5, 7, 2] == pytest.approx(1.5)
    assert np.isnan(points[0, 0]).all()
    assert points_to_depth(points, CAM)[5, 7] == 7500 and points_to_depth(points, CAM)[0, 0] == 0


@settings(max_examples=60, deadline=None)
@given(u=st.integers(0, 639), v=st.integers(0, 479), z=st.floats(0.3, 8.0))
def test_unproject_then_project_returns_the_pixel(u, v, z):
    for cam in (CAM, DISTORTED):
        p = unproject(np.array([u, v], float), z, cam)
        assert p[2] == pytest.approx(z)
        assert np.allclose(project(p, cam), [u, v], atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(x=st.floats(-1, 1), y=st.floats(-1, 1), z=st.floats(0.5, 5))
def test_project_then_unproject_returns_the_point(x, y, z):
    p = np.array([x * z * 0.5, y * z * 0.4, z])
    assert np.allclose(unproject(project(p, CAM), z, CAM), p, atol=1e-9)


def test_nan_in_gives_nan_out():
    assert np.isnan(project(np.array([np.nan, 0.0, 1.0]), CAM)).all()
    assert np.isnan(project(np.array([0.0, 0.0, -1.0]), CAM)).all()  # behind the camera
    assert np.isnan(unproject(np.array([10.0, 10.0]), np.nan, CAM)).all()


def test_shape_errors_name_the_argument():
    with pytest.raises(ShapeError, match="points"):
        project(np.zeros((4, 2)), CAM)
    with pytest.raises(ShapeError, match="depth"):
        depth_to_points(np.zeros((10, 10), np.uint16), CAM)
