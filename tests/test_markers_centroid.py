"""The 3D centroid of a marker blob and its bias correction, on ideal spheres with known centres."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twistcap import CameraModel
from twistcap.calib import unproject
from twistcap.markers import marker_position
from twistcap.markers._kernels import blob_position, component_pixels, mean_hsv_at
from twistcap.markers.hsv import mean_hsv

CAM = CameraModel(640, 480, 525.0, 525.0, 319.5, 239.5)


def sphere_pixels(centre, radius, camera=CAM):
    """Pixels whose rays hit the sphere, and the hit points (exact ray casting)."""
    uv = np.array([centre[0] / centre[2] * camera.fx + camera.cx, centre[1] / centre[2] * camera.fy + camera.cy])
    r_px = radius * camera.fx / centre[2] * 1.2 + 2
    v, u = np.mgrid[int(uv[1] - r_px):int(uv[1] + r_px) + 1, int(uv[0] - r_px):int(uv[0] + r_px) + 1]
    d = unproject(np.stack([u.ravel(), v.ravel()], -1).astype(float), 1.0, camera)
    b = -2 * d @ centre
    a = np.sum(d * d, axis=1)
    c = centre @ centre - radius**2
    disc = b * b - 4 * a * c
    hit = disc > 0
    t = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
    return d[hit] * t[:, None]


def test_uncorrected_centroid_is_two_thirds_of_the_radius_in_front():
    centre = np.array([0.05, -0.02, 1.2])
    pts = sphere_pixels(centre, 0.02)
    mean = marker_position(pts)
    assert len(pts) > 200
    offset = np.linalg.norm(mean - centre)
    assert offset == pytest.approx(2 * 0.02 / 3, rel=0.03)  # 13.3 mm: the derivation in centroid.py
    assert mean[2] < centre[2]  # in front, towards the camera


@pytest.mark.parametrize("distance", [0.8, 1.2, 1.5, 2.5])
def test_corrected_centroid_recovers_the_centre(distance):
    centre = np.array([-0.1, 0.07, distance])
    pts = sphere_pixels(centre, 0.02)
    assert np.linalg.norm(marker_position(pts, radius_m=0.02) - centre) < 2e-5


def test_correction_handles_partly_hidden_marker():
    centre = np.array([0.0, 0.0, 1.3])
    pts = sphere_pixels(centre, 0.02)
    half = pts[pts[:, 0] < centre[0] + 0.006]  # the right part hidden behind something
    assert np.linalg.norm(marker_position(half, radius_m=0.02) - centre) < 1e-4
    # the plain 2R/3 shift would be millimetres off here
    mean = marker_position(half)
    shifted = mean + 2 * 0.02 / 3 * mean / np.linalg.norm(mean)
    assert np.linalg.norm(shifted - centre) > 0.002


def test_noise_and_flying_pixels():
    rng = np.random.default_rng(0)
    centre = np.array([0.1, 0.0, 1.4])
    pts = sphere_pixels(centre, 0.02)
    sigma = 0.0015 * 1.4**2
    noisy = pts * (1 + sigma * rng.standard_normal(len(pts)) / pts[:, 2])[:, None]  # noise along each ray
    flying = pts[:8] * np.array([1, 1, 1.0])[None] * (1 + 0.4 * rng.random((8, 1)))  # far behind: background mix
    est = marker_position(np.vstack([noisy, flying]).astype(np.float32), radius_m=0.02)
    assert np.linalg.norm(est - centre) < 0.001


def test_no_valid_point_gives_nan():
    assert np.isnan(marker_position(np.full((10, 3), np.nan, np.float32), radius_m=0.02)).all()


# --- numba kernels agree with their NumPy twins -------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), nan_fraction=st.floats(0, 0.5), radius=st.sampled_from([0.0, 0.015, 0.02]))
def test_blob_position_kernel_matches_numpy(seed, nan_fraction, radius):
    rng = np.random.default_rng(seed)
    centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.8, 2.0)])
    pts = sphere_pixels(centre, 0.02)
    pts = pts * (1 + 0.002 * rng.standard_normal(len(pts)))[:, None]
    pts[rng.random(len(pts)) < nan_fraction] = np.nan
    pts[rng.random(len(pts)) < 0.03, 2] += 0.2  # depth outliers
    image = np.full((1, len(pts), 3), np.nan, np.float32)
    image[0] = pts
    rows, cols = np.zeros(len(pts), np.int64), np.arange(len(pts), dtype=np.int64)
    a = blob_position(image, rows, cols, radius, 0.03, 3)
    b = marker_position(image[0], radius_m=radius or None, outlier_m=0.03)
    np.testing.assert_allclose(a, b, atol=1e-9, equal_nan=True)


def test_component_pixels_and_mean_hsv_kernels_match_numpy(rng):
    labels = rng.integers(0, 4, (30, 40)).astype(np.int32)
    rows, cols = component_pixels(labels, 2, 5, 3, 20, 15, 100, 50)
    rr, cc = np.nonzero(labels[3:18, 5:25] == 2)
    np.testing.assert_array_equal(rows, rr + 3 + 50)
    np.testing.assert_array_equal(cols, cc + 5 + 100)
    hsv = rng.integers(0, 180, (30, 40, 3)).astype(np.uint8)
    a = mean_hsv_at(hsv, rows, cols, 100, 50, 5.0)
    b = mean_hsv(hsv[rows - 50, cols - 100], 5.0)
    np.testing.assert_allclose(a, b, atol=1e-9)


def _disc_scene(centre_uv, radius_px, occluder_u=None, shape=(60, 80), nan_band=2):
    """A point map (H, W, 3; only z matters) with a marker disc at depth 1.5 m before a wall at 1.6 m and,
    optionally, an occluder at 1.4 m over the columns left of ``occluder_u`` whose edge has no depth (a real
    sensor's silhouette); and the marker's visible pixels (rows, cols)."""
    H, W = shape
    v, u = np.mgrid[0:H, 0:W]
    points = np.zeros((H, W, 3))
    points[..., 2] = 1.6
    on_disc = (u - centre_uv[0]) ** 2 + (v - centre_uv[1]) ** 2 <= radius_px ** 2
    points[on_disc, 2] = 1.5
    visible = on_disc.copy()
    if occluder_u is not None:
        points[u < occluder_u, 2] = 1.4
        visible &= u >= occluder_u
        points[(u >= occluder_u - nan_band) & (u < occluder_u + nan_band), 2] = np.nan
    rows, cols = np.nonzero(visible)
    return points, rows, cols


def test_a_partly_hidden_marker_is_centred_on_its_outline_not_on_its_pixels():
    from twistcap.markers.centroid import hidden_disc_centre

    centre = np.array([40.3, 30.6])
    points, rows, cols = _disc_scene(centre, 9.0, occluder_u=37)  # a fifth of the disc hidden
    found = hidden_disc_centre(rows, cols, points, 9.0, 1.5, 0.02)
    assert np.hypot(cols.mean() - centre[0], rows.mean() - centre[1]) > 1.5  # what the centroid says
    assert found is not None and np.hypot(found[0] - centre[0], found[1] - centre[1]) < 0.3
    # cut by the image border instead: the same
    points, rows, cols = _disc_scene(np.array([4.4, 30.6]), 9.0)
    rows, cols = rows[cols >= 0], cols[cols >= 0]
    found = hidden_disc_centre(rows, cols, points, 9.0, 1.5, 0.02)
    assert found is not None and np.hypot(found[0] - 4.4, found[1] - 30.6) < 0.3
    # whole: the centroid stands; nearly all hidden: no centre to be had
    points, rows, cols = _disc_scene(centre, 9.0)
    assert hidden_disc_centre(rows, cols, points, 9.0, 1.5, 0.02) is None
    points, rows, cols = _disc_scene(centre, 9.0, occluder_u=49)
    assert hidden_disc_centre(rows, cols, points, 9.0, 1.5, 0.02) is None


def test_the_centre_on_its_ray_is_not_pulled_towards_the_camera_by_depth_noise():
    """A sphere's distance along its centre's ray, fitted to a cap whose depths are noisy along the pixels' rays
    (sigma 4.9 mm: the synthetic sensor's at 1.8 m). Fitted as the distance of each point to the sphere's surface,
    the noise (squared, wherever the surface is oblique to the ray) pulled the centre towards the camera, by 1.0 mm
    here; each point's residual along its own ray is unbiased."""
    from twistcap.markers.centroid import depth_on_ray

    rng = np.random.default_rng(3)
    centre = np.array([0.06, -0.03, 1.8])
    ray = centre / np.linalg.norm(centre)
    pts = sphere_pixels(centre, 0.02)
    sigma = 0.0015 * 1.8 ** 2
    errors = []
    for _ in range(200):
        noisy = pts * (1 + sigma * rng.standard_normal(len(pts)) / np.linalg.norm(pts, axis=1))[:, None]
        errors.append(depth_on_ray(noisy, ray, 0.02, float(centre @ ray) - 0.013) - np.linalg.norm(centre))
    errors = np.array(errors)
    assert abs(errors.mean()) < 0.15e-3  # measured: -0.002 mm (the surface distance's fit: -1.01)
    assert errors.std() < 1.5e-3  # measured: 0.55 mm (0.54)
