"""Twist: the link frame, the paper's vote, the measured angle, and the end-to-end run."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twistcap.config import TwistConfig, load_session_config
from twistcap.geometry import axis_angle_matrix, normalize, rigid
from twistcap.io import open_recording
from twistcap.io.results import read_twist_csv
from twistcap.pipeline import run
from twistcap.synth import SynthTruth
from twistcap.twist import fit_twist, link_frame, vote
from twistcap.cli import main

from .conftest import copied_run, make_recording

CONFIG = TwistConfig()


def limb_surface(n=400, radius=0.035, length=0.26, seed=0):
    """Visible half of a cylinder (axis along camera x at 1.2 m), and the marker line 6 cm in front of it."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.03, length - 0.03, n)
    phi = rng.uniform(-np.pi / 2 * 0.9, np.pi / 2 * 0.9, n)  # 0 = facing the camera
    axis_pt = np.array([-0.13, 0.0, 1.2])
    pts = axis_pt + np.stack([s, radius * np.sin(phi), -radius * np.cos(phi)], -1)
    markers = (axis_pt + [0.0, 0.0, -0.06], axis_pt + [length, 0.004, -0.055])
    return pts, markers, axis_pt


def test_link_frame_positive_rotation_moves_the_visible_surface_towards_plus_y():
    pts, (a, b), axis_pt = limb_surface()
    L = link_frame(a, b)
    x, y, z = L[:, 0], L[:, 1], L[:, 2]
    assert np.allclose(L.T @ L, np.eye(3)) and np.linalg.det(L) > 0
    assert z @ normalize(0.5 * (a + b)) > 0.99  # z_L points away from the camera
    R = axis_angle_matrix(x, np.radians(2.0))
    flow = (pts - axis_pt) @ R.T + axis_pt - pts
    local = flow @ L
    front = np.abs((pts - axis_pt) @ y) < 0.01  # points facing the camera
    assert (local[front, 1] > 0).all()  # towards +y_L
    assert (local[:, 2] > 1e-4).any() and (local[:, 2] < -1e-4).any()  # z flows take both signs


def test_vote_rule_as_published():
    pts, (a, b), axis_pt = limb_surface()
    L = link_frame(a, b)
    for sign in (1, -1):
        R = axis_angle_matrix(L[:, 0], np.radians(3.0 * sign))
        local = ((pts - axis_pt) @ R.T + axis_pt - pts) @ L
        assert vote(local, CONFIG).direction == sign
    shift = np.tile([0.0, 0.002, 0.0015], (len(pts), 1))  # translation: +y but z of one sign only
    assert vote(shift, CONFIG).direction == 0
    few = np.zeros((100, 3))
    few[:50, 1] = 0.002
    few[:50, 2] = 0.002
    few[50:54, 2] = -0.002  # the smaller z bin under 10 % of the larger: no rotation
    assert vote(few, CONFIG).direction == 0
    few[50:56, 2] = -0.002  # 6 of 50: enough
    assert vote(few, CONFIG).direction == 1


@settings(max_examples=40, deadline=None)
@given(theta=st.floats(-10, 10), swing=st.floats(0, 8), sx=st.floats(-1, 1), sy=st.floats(-1, 1),
       tx=st.floats(-0.01, 0.01), ty=st.floats(-0.01, 0.01), tz=st.floats(-0.01, 0.01))
def test_measured_angle_recovers_twist_whatever_the_swing_and_axis_offset(theta, swing, sx, sy, tx, ty, tz):
    pts, (a, b), axis_pt = limb_surface(seed=1)
    x = normalize(b - a)  # the marker line, not the limb's axis
    twist = rigid(axis_angle_matrix(normalize(np.array([1.0, 0.0, 0.0])), np.radians(theta)), np.zeros(3))
    twist[:3, 3] = axis_pt - twist[:3, :3] @ axis_pt  # about the limb's own axis, 6 cm behind the markers
    sw_axis = normalize(np.array([0.0, sx, sy]) + [0.0, 1e-3, 0.0])
    S = axis_angle_matrix(sw_axis, np.radians(swing))
    swing_T = rigid(S, np.array([tx, ty, tz]) + a - S @ a)
    T = swing_T @ twist
    end = pts @ T[:3, :3].T + T[:3, 3]
    fit = fit_twist(pts, end, np.array([1.0, 0.0, 0.0]), CONFIG)
    assert np.degrees(fit.rate_rad) == pytest.approx(theta, abs=1e-6)
    # about the marker line (tilted 1 degree from the axis) the error stays second order
    assert np.degrees(fit_twist(pts, end, x, CONFIG).rate_rad) == pytest.approx(theta, abs=0.15 + 0.02 * swing)


def test_measured_angle_rejects_wrong_flows(rng):
    pts, _, axis_pt = limb_surface(seed=2)
    R = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), np.radians(4.0))
    end = (pts - axis_pt) @ R.T + axis_pt + rng.normal(0, 0.0005, pts.shape)
    wrong = rng.random(len(pts)) < 0.25
    end[wrong] += rng.normal(0, 0.01, (wrong.sum(), 3))  # a quarter of the matches landed elsewhere
    fit = fit_twist(pts, end, np.array([1.0, 0.0, 0.0]), CONFIG)
    assert np.degrees(fit.rate_rad) == pytest.approx(4.0, abs=0.3)
    assert fit.inlier_fraction < 0.85 and fit.stderr_rad > 0
    assert np.isnan(fit_twist(pts[:5], end[:5], np.array([1.0, 0.0, 0.0]), CONFIG).rate_rad)  # too few flows


def test_the_motion_is_drawn_from_the_trusted_flows_and_the_others_join_it(rng):
    """Half the flows turn with the limb (4 deg); the other half, on a surface that slides past it, follow another
    motion. Drawn from the trusted half, RANSAC takes the limb's motion and the others stay out. Fewer trusted
    flows than ``min_flows`` are enough to draw from; fewer than ``min_trusted_flows`` give no rate at all."""
    pts, _, axis_pt = limb_surface(n=300, seed=7)
    R = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), np.radians(4.0))
    end = (pts - axis_pt) @ R.T + axis_pt + rng.normal(0, 0.0003, pts.shape)
    other = np.arange(len(pts)) >= 150
    end[other] = pts[other] + [0.0, 0.012, 0.0]  # sliding past, 12 mm a frame
    fit = fit_twist(pts, end, np.array([1.0, 0.0, 0.0]), CONFIG, trusted=~other)
    assert np.degrees(fit.rate_rad) == pytest.approx(4.0, abs=0.2)
    assert not fit.inliers[other].any()
    few = np.zeros(len(pts), dtype=bool)
    few[:CONFIG.min_trusted_flows] = True  # fewer trusted flows than min_flows, but enough to draw from
    assert np.degrees(fit_twist(pts, end, np.array([1.0, 0.0, 0.0]), CONFIG, trusted=few).rate_rad) == \
        pytest.approx(4.0, abs=0.2)
    few[CONFIG.min_trusted_flows - 1] = False
    assert np.isnan(fit_twist(pts, end, np.array([1.0, 0.0, 0.0]), CONFIG, trusted=few).rate_rad)


def _along_ray_noise(points, sigma, rng):
    """Move points along their viewing rays by N(0, sigma) metres (a depth sensor's error; sigma a number or
    one per point)."""
    return points * (1.0 + rng.normal(0.0, sigma, len(points)) / np.linalg.norm(points, axis=1))[:, None]


def _turned_and_moved(pts, axis_pt, theta_deg, rng):
    """Limb points twisted by theta about x through axis_pt, moved by a few mm, with 0.2 mm of image noise
    (across the viewing rays)."""
    R = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), np.radians(theta_deg))
    end = (pts - axis_pt) @ R.T + axis_pt + [0.002, -0.001, 0.003]
    return end + np.cross(normalize(end), rng.normal(0, 0.0002, end.shape))


def _signed_fit_errors(rng, seed, depth_sigmas, fits):
    """Twenty +-6 deg twists of a limb surface seen with depth noise along the rays: for each named fit, its
    errors in degrees, signed so that a fit reading low is negative. ``depth_sigmas(n)`` gives the start and
    end points' depth sigmas; ``fits[name](start, end, start_sigma, end_sigma)`` a TwistFit."""
    pts, _, axis_pt = limb_surface(n=250, seed=seed)
    errors = {name: [] for name in fits}
    for trial in range(20):
        theta = 6.0 if trial % 2 else -6.0
        end = _turned_and_moved(pts, axis_pt, theta, rng)
        s_start, s_end = depth_sigmas(len(pts))
        start, end = _along_ray_noise(pts, s_start, rng), _along_ray_noise(end, s_end, rng)
        for name, fit in fits.items():
            errors[name].append((np.degrees(fit(start, end, s_start, s_end).rate_rad) - theta) * np.sign(theta))
    return {name: np.array(e) for name, e in errors.items()}


def _rmse(errors):
    return float(np.sqrt(np.mean(np.square(errors))))


X_AXIS = np.array([1.0, 0.0, 0.0])
JOINT = TwistConfig(fit_space="joint")


def test_joint_fit_beats_the_3d_fit_when_depth_is_the_noisy_part(rng):
    """Stereo-like flows: depths off by 2 mm along the rays, image positions by 0.2 mm across them. The joint
    fit (start depths as unknowns, depths down-weighted) is unbiased and far more precise than 3D Kabsch; a
    fit that took the noisy start depths as exact lever arms would read low."""
    kabsch = TwistConfig(fit_space="3d")
    errors = _signed_fit_errors(rng, 3, lambda n: (0.002, 0.002), {
        "3d": lambda a, b, sa, sb: fit_twist(a, b, X_AXIS, kabsch),
        "joint": lambda a, b, sa, sb: fit_twist(a, b, X_AXIS, JOINT)})
    assert _rmse(errors["joint"]) < 0.5 * _rmse(errors["3d"])
    assert _rmse(errors["joint"]) < 0.25  # degrees
    assert abs(np.mean(errors["joint"])) < 0.1  # no scale bias


def test_joint_fit_uses_each_depths_own_precision(rng):
    """Depths as a stereo matcher gives them: each with its own precision (0.3-5 mm). Given those standard
    deviations the joint fit weights each depth by them and is more precise than with one weight for all,
    without a bias."""
    errors = _signed_fit_errors(rng, 4, lambda n: np.exp(rng.uniform(np.log(3e-4), np.log(5e-3), (2, n))), {
        "one weight": lambda a, b, sa, sb: fit_twist(a, b, X_AXIS, JOINT),
        "own sigma": lambda a, b, sa, sb: fit_twist(a, b, X_AXIS, JOINT, start_sigma=sa, end_sigma=sb)})
    # measured: 0.090 against 0.133 deg
    assert _rmse(errors["own sigma"]) < 0.8 * _rmse(errors["one weight"])
    assert abs(np.mean(errors["own sigma"])) < 0.1


def test_the_joint_fit_puts_each_end_between_its_two_depth_measurements(rng):
    """Each flow's point is measured twice along the rays, at the start and at the end; the fit's end depths
    (``end_depth_m``) combine the two, so they are nearer the truth than the measured ends: by 1 / sqrt(2) for two
    raw depths, by sqrt(q / (1 + q)) when the start's variance is q times the end's."""
    pts, _, axis_pt = limb_surface(n=250, seed=4)
    true_end = _turned_and_moved(pts, axis_pt, 5.0, rng)
    ratios = {}
    for q in (1.0, 0.25):
        start = _along_ray_noise(pts, 0.002 * np.sqrt(q), rng)
        end = _along_ray_noise(true_end, 0.002, rng)
        fit = fit_twist(start, end, X_AXIS, JOINT, start_variance_ratio=np.full(len(pts), q))
        true_depth = np.linalg.norm(true_end, axis=1)
        fitted, measured = fit.end_depth_m[fit.inliers], np.linalg.norm(end, axis=1)[fit.inliers]
        ratios[q] = _rmse(fitted - true_depth[fit.inliers]) / _rmse(measured - true_depth[fit.inliers])
    assert ratios[1.0] == pytest.approx(np.sqrt(0.5), abs=0.06)  # measured: 0.686
    assert ratios[0.25] == pytest.approx(np.sqrt(0.2), abs=0.06)  # measured: 0.455


def test_a_start_depth_known_to_be_better_weighs_more(rng):
    """Starts whose depths were averaged over earlier frames (variance q = 0.25 of a raw depth's): told so, the
    fit is more precise than when it takes them for raw depths, and reads no bias."""
    q = 0.25
    pts, _, axis_pt = limb_surface(n=250, seed=5)
    errors = {"told": [], "not told": []}
    for trial in range(16):
        theta = 6.0 if trial % 2 else -6.0
        end = _along_ray_noise(_turned_and_moved(pts, axis_pt, theta, rng), 0.003, rng)
        start = _along_ray_noise(pts, 0.003 * np.sqrt(q), rng)
        for name, ratio in (("told", np.full(len(pts), q)), ("not told", None)):
            fit = fit_twist(start, end, X_AXIS, JOINT, start_variance_ratio=ratio)
            errors[name].append((np.degrees(fit.rate_rad) - theta) * np.sign(theta))
    assert _rmse(errors["told"]) < 0.95 * _rmse(errors["not told"])  # measured: 0.091 against 0.103 deg
    assert abs(np.mean(errors["told"])) < 0.1


def test_the_automatic_depth_weight_is_the_median_of_the_recent_fits_own(rng):
    """One fit's depth weight from its residuals scatters by 2-3x between frames, and on a coarse print the gain
    followed it (1.026 / 1.019 with a weight per fit, 1.012 / 1.017 pooled over 30 fits; docs/history.md). With
    recent weights given, the fit uses the median of those and its own, and still reports its own."""
    pts, _, axis_pt = limb_surface(n=250, seed=6)
    end = _turned_and_moved(pts, axis_pt, 5.0, rng)
    start, end = _along_ray_noise(pts, 0.002, rng), _along_ray_noise(end, 0.002, rng)
    own = fit_twist(start, end, X_AXIS, JOINT)
    assert 0.05 < own.depth_weight < 1.0
    pooled = fit_twist(start, end, X_AXIS, JOINT, recent_depth_weights=[0.9] * 29)
    fixed = fit_twist(start, end, X_AXIS, TwistConfig(fit_space="joint", depth_weight=0.9))
    assert pooled.rate_rad == pytest.approx(fixed.rate_rad, abs=1e-12)
    assert pooled.rate_rad != pytest.approx(own.rate_rad, abs=1e-6)
    assert pooled.depth_weight == pytest.approx(own.depth_weight, abs=1e-12)
    assert fit_twist(start, end, X_AXIS, JOINT, recent_depth_weights=[0.9]).rate_rad == pytest.approx(
        fit_twist(start, end, X_AXIS, TwistConfig(fit_space="joint", depth_weight=(0.9 + own.depth_weight) / 2)
                  ).rate_rad, abs=1e-12)  # the median of two: their mean


def test_joint_fit_kernel_matches_numpy_reference(rng):
    """The numba Gauss-Newton step of the joint fit is the twin of the NumPy one: same residuals, same reduced
    normal equations over the inliers, same per-flow terms (random flows, a motion away from identity)."""
    from twistcap.twist._kernels import normal_equations as kernel
    from twistcap.twist.estimate import normal_equations

    n = 60
    pts, _, _ = limb_surface(n=n, seed=5)
    d = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    s_meas = np.linalg.norm(pts, axis=1)
    s = s_meas + rng.normal(0, 0.002, n)
    R = axis_angle_matrix(normalize(np.array([1.0, 0.2, -0.1])), np.radians(4.0))
    t = np.array([0.003, -0.002, 0.004])
    end = pts @ R.T + t + rng.normal(0, 0.001, (n, 3))
    B = rng.normal(size=(n, 3, 3))
    ws = rng.uniform(0.1, 1.0, n)
    inliers = rng.random(n) > 0.2
    axis, centre = normalize(np.array([1.0, 0.1, 0.05])), np.array([-0.1, 0.01, 1.25])
    xi = rng.uniform(-0.4, 0.4, n)  # positions along the link: the profile's column is exercised too
    for gamma in (0.0, np.radians(3.0)):
        H, rhs, r, Jtg, gtr, gg = np.zeros((7, 7)), np.zeros(7), np.zeros((n, 4)), np.zeros((n, 7)), np.zeros(n), \
            np.zeros(n)
        kernel(d, s, s_meas, R, t, end, B, ws, inliers, True, H, rhs, r, Jtg, gtr, gg, axis, centre, xi, gamma)
        want = normal_equations(d, s, s_meas, R, t, end, B, ws, inliers, axis, centre, xi, gamma)
        for got, expected in zip((H, rhs, r, Jtg, gtr, gg), want):
            np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)
        H_before = H.copy()
        kernel(d, s, s_meas, R, t, end, B, ws, ~inliers, False, H, rhs, r, Jtg, gtr, gg, axis, centre, xi,
               gamma)  # residuals only
        np.testing.assert_array_equal(H, H_before)


def test_limb_axis_from_surface_normals_ignores_the_outline(rng):
    """The axis is what the surface normals are perpendicular to: a tapered limb (a cone) seen on one side,
    with a lopsided selection (a wedge cut out at one end, as the marker exclusion does), noisy normals. The
    principal direction of the points tilts with the outline; the normals' null direction does not."""
    from twistcap.twist.tracker import surface_axis

    true_axis = normalize(np.array([1.0, 0.15, 0.1]))
    u = normalize(np.cross(true_axis, [0.0, 0.0, 1.0]))
    w = np.cross(true_axis, u)
    s = rng.uniform(0.0, 0.26, 3000)
    phi = rng.uniform(-1.4, 1.4, 3000)
    keep = ~((s > 0.2) & (phi > 0))  # the lopsided outline
    s, phi = s[keep], phi[keep]
    radius, slope = 0.045 - 0.06 * s, 0.06  # 4.5 cm at the elbow to 2.9 cm at the wrist
    radial = np.cos(phi)[:, None] * -w + np.sin(phi)[:, None] * u
    points = s[:, None] * true_axis + radius[:, None] * radial
    normals = normalize(radial + slope * true_axis + rng.normal(0, 0.03, radial.shape))
    marker_axis = normalize(true_axis + [0.0, 0.08, 0.0])  # the skin markers' line, ~5 deg off
    axis = surface_axis(normals, marker_axis)
    assert np.degrees(np.arccos(min(1.0, axis @ true_axis))) < 0.3
    d = points - points.mean(axis=0)
    pca = np.linalg.eigh(d.T @ d)[1][:, -1]
    assert np.degrees(np.arccos(min(1.0, abs(pca @ true_axis)))) > 1.0  # what the old estimate did
    assert np.array_equal(surface_axis(normals[:10], marker_axis), marker_axis)  # too few: the markers


def test_the_pooled_axis_holds_under_the_normals_noise_of_a_far_sensor(rng):
    """A tapered limb's visible half, at 1.6 m, its normals disturbed in the image plane as a depth sensor's
    gradient noise disturbs them (0.25 rad: the subject at 1.8 m), 2 s of frames. Taken as the same in every
    direction of the tangent plane the noise leaves the pooled axis leaning towards the camera (the visible half
    tells a tilt there from a taper by few normals); measured on pairs of points along the limb
    (twist.tracker.normal_noise) it does not."""
    from twistcap.twist.tracker import LimbModel, normal_noise

    true_axis = normalize(np.array([1.0, -0.2, 0.15]))
    u = normalize(np.cross(true_axis, [0.0, 0.0, 1.0]))
    w = np.cross(true_axis, u)  # away from the camera
    start = np.array([-0.13, 0.0, 1.6])
    ends = (start + 0.05 * u, start + 0.26 * true_axis + 0.05 * u)  # markers off the axis, parallel to it

    def frame():
        s, phi = rng.uniform(0.03, 0.23, 250), rng.uniform(-1.4, 1.4, 250)
        radius, slope = 0.04 - 0.05 * s, 0.05
        radial = np.cos(phi)[:, None] * -w + np.sin(phi)[:, None] * u
        points = start + s[:, None] * true_axis + radius[:, None] * radial
        normals = radial + slope * true_axis
        image_plane = np.zeros((250, 3))
        image_plane[:, :2] = rng.normal(0.0, 0.25, (250, 2))
        return points, normalize(normals / np.linalg.norm(normals, axis=1, keepdims=True) + image_plane)

    points, normals = frame()
    noise = normal_noise(points, normals, true_axis)
    assert noise[2, 2] < 0.3 * noise[0, 0]  # little along the ray: the noise is the image plane's
    errors = {}
    for measured in (False, True):
        limb = LimbModel(TwistConfig())
        for k in range(60):
            points, normals = frame()
            limb.add(ends, k / 30, normals, None, points if measured else None)
        axis = limb.axis(normalize(ends[1] - ends[0]))
        errors[measured] = np.degrees(np.arccos(min(1.0, axis @ true_axis)))
    assert errors[True] < 2.0, errors  # measured: 0.6-1.5 deg over five seeds (isotropic: 4.6-5.4)
    assert errors[False] > 2.0 * errors[True], errors  # what the same-in-every-direction noise did


def test_limb_surface_keeps_the_forearm_and_drops_the_torso_beside_and_in_front_of_it(rng):
    """A forearm lying against the torso: the visible half of a tapered elliptic cylinder (36 x 28 mm, turned
    and tilted), and beside it as many points of a torso-like surface (curving gently, normals towards the
    camera), all within the link's selection box. Noisy points and normals, as the HCH planes give them. The
    limb's normal lines meet at its axis, the torso's do not."""
    from twistcap.twist.select import limb_surface as on_limb

    axis = normalize(np.array([1.0, 0.1, 0.15]))
    u = normalize(np.cross(axis, [0.0, 0.0, 1.0]))
    w = np.cross(axis, u)  # away from the camera
    centre = np.array([0.0, 0.0, 1.3])
    s = rng.uniform(-0.1, 0.1, 300)
    phi = rng.uniform(-1.5, 1.5, 300)  # 0: facing the camera
    turn = 0.7  # the ellipse's axes are not the camera's
    a, b = 0.036 * (1 - 0.8 * s), 0.028 * (1 - 0.8 * s)  # tapering towards the wrist
    ca, sa = np.cos(phi + turn), np.sin(phi + turn)
    ex, ey = a * sa, -b * ca  # ellipse point in its own axes, then turned back by ``turn``
    px, py = ex * np.cos(-turn) - ey * np.sin(-turn), ex * np.sin(-turn) + ey * np.cos(-turn)
    nx, ny = sa / a, -ca / b
    qx, qy = nx * np.cos(-turn) - ny * np.sin(-turn), nx * np.sin(-turn) + ny * np.cos(-turn)
    limb = centre + s[:, None] * axis + px[:, None] * u + py[:, None] * w
    limb_n = normalize(qx[:, None] * u + qy[:, None] * w)
    t = rng.uniform(0.04, 0.12, 300)  # the torso: beside the limb, at its depth, bulging a little
    bulge = 0.01 - 0.3 * (t - 0.08) ** 2
    torso = centre + rng.uniform(-0.1, 0.1, 300)[:, None] * axis + t[:, None] * u + bulge[:, None] * w
    torso_n = normalize(-w + 0.6 * (t - 0.08)[:, None] * u + 0.2 * u)
    points = np.concatenate([limb, torso]) + rng.normal(0, 0.0007, (600, 3))
    normals = normalize(np.concatenate([limb_n, torso_n]) + rng.normal(0, 0.03, (600, 3)))
    keep, on_axis = on_limb(points, normals, axis, 0.010)
    assert keep[:300].mean() > 0.95
    assert keep[300:].mean() < 0.05
    off = on_axis - centre
    assert np.linalg.norm(off - (off @ axis) * axis) < 0.006
    # A surface in front of the limb (the torso, seen past the forearm at the serve), facing the camera: the
    # normal lines of its points right in front of the axis pass through it, but 4-6 cm behind themselves, where
    # the limb's own meet it at the limb's radius.
    front = centre + rng.uniform(-0.1, 0.1, (150, 1)) * axis + rng.uniform(-0.012, 0.012, (150, 1)) * u \
        - rng.uniform(0.045, 0.06, (150, 1)) * w
    points2 = np.concatenate([limb, front]) + rng.normal(0, 0.0007, (450, 3))
    normals2 = normalize(np.concatenate([limb_n, np.tile(-w, (150, 1))]) + rng.normal(0, 0.03, (450, 3)))
    keep, _ = on_limb(points2, normals2, axis, 0.010)
    assert keep[:300].mean() > 0.95
    assert keep[300:].mean() < 0.05
    # Normals noisier than the tolerance drop many of the limb's own points; the shell that the kept ones draw
    # about the axis takes them back, and not the torso beside it.
    from twistcap.twist.select import limb_shell

    noisy = normalize(np.concatenate([limb_n, torso_n]) + rng.normal(0, 0.25, (600, 3)))
    keep, on_axis = on_limb(points, noisy, axis, 0.010)
    shell = limb_shell(points, axis, on_axis, keep, 0.005)
    assert keep[:300].mean() < 0.8  # measured: 0.72
    assert shell[:300].mean() > 0.95 and shell[300:].mean() < 0.05  # measured: 0.97, 0.01
    # Without a limb there is no axis to find: a flat patch's normal lines are parallel.
    flat = centre + rng.uniform(-0.1, 0.1, (200, 1)) * axis + rng.uniform(-0.05, 0.05, (200, 1)) * u
    keep, on_axis = on_limb(flat, normalize(np.tile(-w, (200, 1)) + rng.normal(0, 0.03, (200, 3))), axis, 0.010)
    assert np.isnan(on_axis).all() and keep.all()  # ... and nothing better is known: all kept


def test_link_region_kernel_matches_numpy_reference(marker_recording):
    """The selection box's numba kernel and its NumPy twin pick the same pixels, on real renders with the other
    links present (which take the upper arm's points near the elbow)."""
    from twistcap.twist.select import link_region, link_region_reference

    rec = open_recording(marker_recording)
    truth = SynthTruth(marker_recording)
    config = load_session_config(marker_recording / "markers.toml")
    centre = {name: truth.marker_centres[:, k] for k, name in enumerate(truth.marker_names)}
    twist_config = config.twist.for_sensor(False)
    for t in (0, 20, 40):
        points = rec.read(t).points
        for side in "LR":
            a, b = centre[f"{side}_ELBOW"][t], centre[f"{side}_WRIST"][t]
            others = [(centre[f"{s}_SHOULDER"][t], centre[f"{s}_ELBOW"][t]) for s in "LR"]
            fast = link_region(points, a, b, rec.camera, twist_config, others)
            slow = link_region_reference(points, a, b, rec.camera, twist_config, others)
            assert fast.sum() > 300
            assert np.count_nonzero(fast != slow) <= 2  # float32 rounding at the sphere's edge
            alone = link_region(points, a, b, rec.camera, twist_config)
            assert alone.sum() >= fast.sum()


def test_twist_settings_left_to_the_sensor():
    auto = TwistConfig()
    assert (auto.for_sensor(False).fit_space, auto.for_sensor(True).fit_space) == ("joint", "joint")
    from twistcap.config import FlowConfig

    assert (FlowConfig().lk_mask_for(False), FlowConfig().lk_mask_for(True)) == ("symmetric", "surface")
    assert FlowConfig(lk_mask="surface").lk_mask_for(False) == "surface"
    assert TwistConfig(fit_space="3d").for_sensor(True).fit_space == "3d"
    assert auto.for_sensor(False, refined_positions=False).fit_space == "3d"  # HCH-only flows
    assert (auto.for_sensor(False).limb_filter, auto.for_sensor(True).limb_filter) == ("on", "off")
    assert TwistConfig(limb_filter="on").for_sensor(True).limb_filter == "on"
    with pytest.raises(Exception, match="twist.limb_radius_m"):
        TwistConfig(limb_radius_m=(0.05, 0.02))
    with pytest.raises(Exception, match="twist.frame_gap"):
        TwistConfig(frame_gap=0)
    with pytest.raises(Exception, match="twist.keyframe_max_deg"):
        TwistConfig(keyframe_max_deg=-5)
    with pytest.raises(Exception, match="twist.depth_weight_fits"):
        TwistConfig(depth_weight_fits=0)
    with pytest.raises(Exception, match="twist.depth_memory_frames"):
        TwistConfig(depth_memory_frames=-1)


def test_a_start_takes_the_depth_correction_of_the_last_fits_ends_nearby(short_recording):
    """The fit into a frame says how far along its ray each end lies from its measured depth; the next frame's
    starts, sampled anew in that frame, take the correction of the ends within a few millimetres (they share most
    of their depth error) and the lower variance with it. A start with no end nearby stays a raw depth."""
    from scipy.spatial import cKDTree

    from twistcap.twist.tracker import LinkTwist, _DepthMemory

    config = load_session_config(short_recording / "markers.toml")
    link = LinkTwist(config.link[0], config, open_recording(short_recording).camera)
    ends = np.array([[0.0, 0.0, 1.0], [0.004, 0.0, 1.0]])
    link._depth_memory[7] = _DepthMemory(cKDTree(ends), np.array([0.002, 0.002]), np.array([0.5, 0.5]))
    starts = np.array([[0.002, 0.001, 1.0], [0.2, 0.0, 1.0]])
    moved, variance = link._remembered_depths(7, starts)
    assert np.linalg.norm(moved[0]) - np.linalg.norm(starts[0]) == pytest.approx(0.002, abs=1e-9)
    assert np.cross(moved[0], starts[0]) == pytest.approx(np.zeros(3), abs=1e-12)  # along its own ray
    assert variance[0] == pytest.approx(0.5)
    assert np.array_equal(moved[1], starts[1]) and variance[1] == 1.0
    assert link._remembered_depths(8, starts)[1] is None  # no memory of that frame


@pytest.fixture(scope="module")
def run_out(marker_run):
    return marker_run, json.loads((marker_run / "session.json").read_text())


def test_run_measures_twist_of_both_forearms(run_out, marker_recording):
    out, session = run_out
    truth = SynthTruth(marker_recording)
    est = read_twist_csv(out / "twist.csv")
    for link in ("L_FOREARM", "R_FOREARM"):
        true = truth.twist_increments_deg[link]
        rate = est[link]["rate"]
        ok = np.isfinite(rate)
        assert np.sqrt(np.mean((rate[ok] - true[ok]) ** 2)) < 0.7
        fast = ok & (np.abs(true) >= 1)
        assert (est[link]["direction"][fast] == np.sign(true[fast])).mean() >= 0.95
    # R_WRIST hidden in frames 15..24: no rate for R_FOREARM there, the cumulative twist holds still
    r = est["R_FOREARM"]
    assert np.isnan(r["rate"][15:25]).all() and (r["direction"][15:25] == 0).all()
    assert np.all(r["twist"][15:25] == r["twist"][14])
    assert session["quality"]["twist"]["L_FOREARM"]["estimated_fraction"] == 1.0
    assert session["frames_processed"] == 45 and session["twist_method"] == "fit"


def test_run_outputs_and_palm(run_out):
    out, _ = run_out
    with open(out / "twist.csv") as fh:
        header = fh.readline().strip().split(",")
    assert header == ["frame", "time_s", "link", "direction", "twist_rate_deg_per_frame", "twist_deg", "n_flows",
                      "confidence", "proximal_twist_deg", "twist_slope_deg_per_m"]
    rows = list(csv.DictReader(open(out / "palm.csv")))
    left = [r for r in rows if r["link"] == "L_FOREARM"]
    q = np.array([[float(r[k]) for k in ("qw", "qx", "qy", "qz")] for r in left])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    # The palm turns with the twist: its rotation between frames has the twist's angle about the link axis.
    from scipy.spatial.transform import Rotation

    est = read_twist_csv(out / "twist.csv")["L_FOREARM"]
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    turns = np.degrees([(R[i + 1] * R[i].inv()).magnitude() for i in range(len(R) - 1)])
    assert np.corrcoef(turns[1:], np.abs(est["rate"][2:]))[0, 1] > 0.9


def test_vote_method_runs(marker_recording, tmp_path):
    config = load_session_config(marker_recording / "markers.toml", **{"twist.method": "vote"})
    run(open_recording(marker_recording), config, tmp_path)
    truth = SynthTruth(marker_recording)
    est = read_twist_csv(tmp_path / "twist.csv")["L_FOREARM"]
    true = truth.twist_increments_deg["L_FOREARM"]
    fast = np.abs(true) >= 1
    assert (est["direction"][fast] == np.sign(true[fast])).mean() > 0.8
    assert set(np.unique(np.abs(est["rate"][1:]))) <= {0.0, 3.0}  # the paper's constant angle per frame


def test_cli_run_and_eval(marker_run, marker_recording, tmp_path, capsys):
    out = copied_run(marker_run, tmp_path)  # `twistcap run`'s folder
    assert {p.name for p in out.iterdir()} >= {"markers.csv", "twist.csv", "palm.csv", "session.json"}
    assert main(["eval", str(out), "--truth", str(marker_recording)]) == 0
    text = capsys.readouterr().out
    assert "R_FOREARM" in text and "direction ok" in text and (out / "eval.json").exists()


def test_run_without_twist_links_is_an_error(marker_recording, tmp_path, capsys):
    cfg = tmp_path / "m.toml"
    text = (marker_recording / "markers.toml").read_text().replace("twist = true", "twist = false")
    cfg.write_text(text)
    assert main(["run", str(marker_recording), "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "no [[link]] with twist = true" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_keyframes_stop_a_still_forearm_from_drifting(tmp_path):
    """Arms that swing and bend without twisting (1.5 s): frame-to-frame increments add their errors up as a
    random walk; fused with matches against a kept keyframe they do not. The depth memory is off in both runs: it
    steadies the frame-to-frame increments too (4.1 deg here with it, keyframes 3.9), and this is the keyframes'
    test."""
    from tests.conftest import make_recording
    from twistcap.evaluation import score_twist

    path = make_recording(tmp_path, "still", frames=45, seed=1, **{"parametric.twist_amplitude_deg": 0.0})
    truth = SynthTruth(path)
    drift = {}
    for name, overrides in (("keyframes", {}), ("frame to frame", {"twist.keyframe_max_deg": 0})):
        overrides["twist.depth_memory_frames"] = 0
        run(open_recording(path), load_session_config(path / "markers.toml", **overrides), tmp_path / name)
        drift[name] = sum(s["max_abs_twist_deg"] for s in score_twist(tmp_path / name, truth).values())
    # measured: 2.8 deg (both forearms' largest |twist| added) against 4.8
    assert drift["keyframes"] < 0.75 * drift["frame to frame"]
    assert drift["keyframes"] < 6.0


def test_a_lost_rate_does_not_hold_the_search_at_a_stale_prediction(tmp_path):
    """At 15 fps the twist turns by up to 17.5 deg/frame. When a frame's match failed, the next searches were
    centred on the last measured rate while the limb slowed and turned back, and failed too: the left forearm
    went without a rate from frame 21 to 39 (68 % of frames estimated, the 1-s window 4.0 deg). A failed match is
    now tried again without the prediction."""
    rec = make_recording(tmp_path, "f15", frames=45, fps=15.0, **{"parametric.twist_hz": 0.6})
    run(open_recording(rec), load_session_config(rec / "markers.toml"), tmp_path / "out")
    truth = SynthTruth(rec)
    for link, d in read_twist_csv(tmp_path / "out" / "twist.csv").items():
        estimated = np.isfinite(d["rate"])
        assert estimated.mean() >= 0.9, link
        longest = run_length = 0
        for missing in ~estimated[5:]:  # after the first frames, which start without a prediction
            run_length = run_length + 1 if missing else 0
            longest = max(longest, run_length)
        assert longest <= 3, link  # measured: 2
        true = truth.twist_increments_deg[link][d["frame"]]
        ok = estimated & (np.abs(true) >= 1.0)
        assert np.mean(np.sign(d["rate"][ok]) == np.sign(true[ok])) >= 0.95, link


def test_a_link_first_seen_in_a_fast_twist_is_measured_from_its_second_increment(tmp_path):
    """Twist 110 deg at 1 Hz: the recording starts at 23 deg/frame. Without a measured rate the search looked
    for no turn only, and the right forearm's first four increments went missing (88 deg of twist lost); turns of
    +-10 and +-20 deg/frame are now tried when that fails."""
    rec = make_recording(tmp_path, "fast", frames=10, **{"parametric.twist_hz": 1.0,
                                                         "parametric.twist_amplitude_deg": 110.0})
    run(open_recording(rec), load_session_config(rec / "markers.toml"), tmp_path / "out")
    truth = SynthTruth(rec)
    for link, d in read_twist_csv(tmp_path / "out" / "twist.csv").items():
        true = truth.twist_increments_deg[link][d["frame"]]
        assert np.all(np.abs(d["rate"][2:] - true[2:]) < 5.0), (link, d["rate"], true)  # NaN fails too


def test_the_gain_standard_error_is_the_spread_of_the_gain_over_noise(rng):
    """A walk-like truth (about 1 deg/frame, 120 frames) read with 0.6 deg/frame of noise: the gain's standard
    error from one render matches the spread of the gain over 400 renders, and the gain itself has no bias."""
    from twistcap.evaluation import gain, gain_stderr

    true = np.sin(np.arange(120) / 6.0) * 1.4
    gains, errors = [], []
    for _ in range(400):
        est = 0.95 * true + rng.normal(0.0, 0.6, true.shape)
        gains.append(gain(est, true))
        errors.append(gain_stderr(est, true))
    assert np.mean(gains) == pytest.approx(0.95, abs=0.01)
    assert np.median(errors) == pytest.approx(np.std(gains), rel=0.15)  # about 0.05
    assert np.isnan(gain_stderr(np.array([1.0, 2.0]), np.array([1.0, 2.0])))  # too few frames


def test_window_error_counts_a_missed_increment(tmp_path):
    """The 1-s window error is the change of the reported cumulative twist against the truth's: a frame without
    a rate (too few flows) costs the increment it missed; windows with more than 5 % of such frames are not
    scored."""
    from types import SimpleNamespace

    from twistcap.evaluation import score_twist

    fps, T = 30.0, 91
    true = np.full(T, 2.0)
    true[0] = 0.0
    rate = true.copy()
    rate[20] = np.nan  # one gap in the windows from frames 1 and 16 (1 of 30 frames: scored)
    rate[70:73] = np.nan  # three in those from 46 and 61 (10 %: not scored)
    twist = np.nancumsum(np.nan_to_num(rate))
    with open(tmp_path / "twist.csv", "w") as f:
        f.write("frame,time_s,link,direction,twist_rate_deg_per_frame,twist_deg,n_flows,confidence\n")
        for t in range(T):
            r = "" if not np.isfinite(rate[t]) or t == 0 else f"{rate[t]:.4f}"
            f.write(f"{t},{t / fps:.6f},L_FOREARM,1,{r},{twist[t]:.4f},{0 if not r else 100},0.5\n")
    truth = SimpleNamespace(fps=fps, twist_increments_deg={"L_FOREARM": true})
    s = score_twist(tmp_path, truth)["L_FOREARM"]
    # windows of 30 frames start at frames 1, 16, 31, 46, 61 (half a window apart)
    assert s["windows"] == 3
    assert s["window_error_median_deg"] == pytest.approx(2.0, abs=1e-3)  # 1 and 16 miss 2 deg, 31 nothing
    assert s["rate_rmse_deg"] == pytest.approx(0.0, abs=1e-3)


def test_robust_rigid_kernel_matches_numpy_reference(rng):
    """The numba RANSAC + Kabsch of the rate fit is the twin of the NumPy one (a limb's flows, a quarter of them
    thrown off by a few millimetres)."""
    from twistcap.twist._kernels import robust_rigid as kernel
    from twistcap.twist.estimate import random_samples, robust_rigid

    pts, _, axis_pt = limb_surface(n=200, seed=3)
    T = rigid(axis_angle_matrix(normalize(np.array([1.0, 0.1, 0.0])), np.radians(5.0)), np.array([0.002, 0, 0]))
    end = pts @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0005, pts.shape)
    end[:50] += rng.normal(0, 0.006, (50, 3))
    triples, probe = random_samples(len(pts), np.random.default_rng(7))
    R0, t0, in0 = robust_rigid(pts, end, triples, probe, 0.003, 0.002, 2.5, 40)
    R1, t1, in1 = kernel(pts, end, triples, probe, 0.003, 0.002, 2.5, 40)
    np.testing.assert_array_equal(in0, in1)
    np.testing.assert_allclose(R0, R1, atol=1e-12)
    np.testing.assert_allclose(t0, t1, atol=1e-12)
    assert in1[50:].mean() > 0.95 and in1[:50].mean() < 0.5


def test_normal_line_vote_kernel_matches_numpy_reference(rng):
    """The numba vote of the limb filter finds the same cell as its NumPy twin (a half cylinder's normals)."""
    from twistcap.twist._kernels import normal_line_peak
    from twistcap.twist.select import normal_line_peak_reference

    phi = rng.uniform(-1.3, 1.3, 300)
    P = np.stack([0.03 * np.sin(phi), -0.03 * np.cos(phi)], axis=1) + rng.normal(0, 0.001, (300, 2))
    N = np.stack([np.sin(phi), -np.cos(phi)], axis=1)
    radii = np.arange(0.015, 0.075 + 1e-9, 0.005)
    got, want = normal_line_peak(P, N, radii, 0.0067), normal_line_peak_reference(P, N, radii, 0.0067)
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.linalg.norm(got) < 0.01  # the axis, at the origin


def _check_profile_ends(out: Path, rec: Path, learnt: int, linear: bool) -> None:
    """twist_deg scores against the truth (the wrist's twist); from frame ``learnt`` on, the proximal twist stays
    near 0 (``linear``) or reads the distal one (rigid); the slope is the ends' difference over a forearm's length."""
    from twistcap.evaluation import evaluate
    from twistcap.io.results import read_twist_csv

    scores = evaluate(out, rec)["twist"]
    for link, d in read_twist_csv(out / "twist.csv").items():
        assert scores[link]["gain"] == pytest.approx(1.0, abs=0.08), link
        late = np.arange(len(d["twist"])) >= learnt
        amplitude = np.nanmax(np.abs(d["twist"][late]))
        proximal = np.nanmax(np.abs(d["proximal_twist"][late]))
        if linear:
            assert proximal < 0.35 * amplitude, link
            turned = late & (np.abs(d["twist"]) > 10.0)  # frame by frame, where the wrist has turned
            assert turned.any() and np.all(np.abs(d["proximal_twist"][turned]) < 0.35 * np.abs(d["twist"][turned]))
        else:
            np.testing.assert_allclose(d["proximal_twist"][late], d["twist"][late], atol=0.03 * amplitude)
        ok = np.abs(d["slope"]) > 1.0
        length = (d["twist"][ok] - d["proximal_twist"][ok]) / d["slope"][ok]
        if ok.any():
            assert np.all((length > 0.15) & (length < 0.4))  # metres: a forearm's length


@pytest.mark.slow
def test_twist_profile_reads_the_wrist_and_the_elbow_ends(tmp_path):
    """A sleeve twisting from 0 at the elbow to the full twist at the wrist: twist_deg follows the wrist (the
    truth), proximal_twist_deg stays near 0 and the slope is the difference over the link's length. The profile is
    learnt within the first 2 s (the prior); ``run`` reads those frames again with the profile learnt by the end
    (twist.hindsight), so the proximal twist stays near 0 from the first frame on. Measured over 2.5 s: the
    proximal twist at most 0.03 of the wrist's, frame by frame; with ``smooth=False`` 0.81 on the right forearm."""
    rec = make_recording(tmp_path, "linear", frames=75, twist_profile="linear", **{"parametric.twist_hz": 0.6})
    result = run(open_recording(rec), load_session_config(rec / "markers.toml"), tmp_path / "out")
    assert result.session["twist_final_profile"] is True
    _check_profile_ends(tmp_path / "out", rec, learnt=0, linear=True)


def test_a_rigid_sleeve_reads_the_same_twist_at_both_ends(marker_run, marker_recording):
    """The default (rigid) sleeve starts as the prior has it: the same twist at the elbow as at the wrist."""
    _check_profile_ends(marker_run, marker_recording, learnt=0, linear=False)


@pytest.mark.parametrize("true_beta", [0.0, 1.0])
def test_the_profile_is_learnt_only_where_the_slopes_show_it(true_beta):
    """LimbModel pools the fits' (twist, slope) pairs over 6 s. On a rigid limb whose slopes scatter by 10 deg (a
    fast motion's), the pooled slope alone read beta up to 0.25 on 13 of 20 such runs; counted only as far as it
    stands out of that scatter, the limb stays rigid. A skin twisting from none at the elbow (slope = distal
    twist) is still learnt at the same scatter."""
    from twistcap.config import TwistConfig
    from twistcap.twist.estimate import TwistFit
    from twistcap.twist.tracker import LimbModel

    for seed in range(5):
        rng = np.random.default_rng(seed)
        limb = LimbModel(TwistConfig())
        for k in range(180):  # 30 fps, fits at the middle of the link
            distal = np.radians(8.0 * np.sin(2 * np.pi * 0.6 * k / 30))
            slope = true_beta * distal + rng.normal(0.0, np.radians(10.0))
            fit = TwistFit(distal * (1 - 0.5 * true_beta), 0.0, 100, 1.0, np.eye(3), np.zeros(3), slope, 0.0, 0.5)
            limb.add_profile(fit, k / 30)
        if true_beta == 0:
            assert limb.beta(0.5) == 0.0, seed
        else:
            assert limb.beta(0.5) == pytest.approx(1.0, abs=0.2), seed


def test_a_profile_under_small_noisy_twists_is_not_read_rigid():
    """A walk turns the forearm by a degree or two a frame, about as much as the fits' twists are off by. That
    noise in the regressor pulled the pooled slope towards rigid (0.78 of a skin's with no twist at the elbow here,
    0.70 on the rendered Qualisys walk); taken out with the fits' own (inflated) standard errors, it reads the skin
    (rho = 2 at the middle of the link: slope = the wrist's twist, twice the middle's)."""
    from twistcap.config import TwistConfig
    from twistcap.twist.estimate import TwistFit
    from twistcap.twist.tracker import STDERR_INFLATION, LimbModel

    noise = np.radians(0.6)
    plain, settled = [], []
    for seed in range(7):
        rng = np.random.default_rng(seed)
        limb = LimbModel(TwistConfig())
        for k in range(300):  # 60 fps, the wrist's twist jitters by 2 deg; the fits at the middle of the link
            distal = np.radians(rng.normal(0.0, 2.0))
            twist = 0.5 * distal + rng.normal(0.0, noise)
            fit = TwistFit(twist, noise / STDERR_INFLATION, 100, 1.0, np.eye(3), np.zeros(3),
                           distal + rng.normal(0.0, np.radians(3.0)), 0.0, 0.5)
            limb.add_profile(fit, k / 60)
        plain.append(limb.sxy / limb.sxx)
        settled.append(limb.rho(settled=True))
    assert np.median(plain) < 0.85 * 2.0  # the premise
    assert np.median(settled) == pytest.approx(2.0, rel=0.1)  # measured: 2.16 (1.65-2.47 over the seeds)


def test_the_twist_reads_true_without_depth_noise_to_hide_a_bias(tmp_path):
    """Without depth noise the twist read 2 % short (0.979, 0.974 here): Lucas-Kanade windows warped on their
    neighbourhood's plane, where a limb's flank curves away within the window. Warped on the quadric fitted to the
    neighbourhood they read true. On the default sensor the bias was hidden: its noise, through the planes that
    lifted the flows' ends (tests/test_flow.py), pushed the other way."""
    from twistcap.evaluation import score_twist

    path = make_recording(tmp_path, "scene", frames=40, **{"parametric.twist_hz": 0.6, "sensor.depth_noise_k": 0.0})
    run(open_recording(path), load_session_config(path / "markers.toml"), tmp_path / "out")
    gains = {link: s["gain"] for link, s in score_twist(tmp_path / "out", SynthTruth(path)).items()}
    assert all(abs(g - 1.0) < 0.015 for g in gains.values()), gains  # measured: 0.994, 0.991
