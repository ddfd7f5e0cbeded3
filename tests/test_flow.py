"""Invisible markers: HCH descriptors (kernels vs NumPy reference), invariance, 3D flow accuracy against
synthetic ground truth and real pairs, the DIS baseline."""

import types
from dataclasses import replace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twistcap import CameraModel, Frame
from twistcap.calib import depth_to_points, ray_map
from twistcap.config import FlowConfig, HCHConfig
from twistcap.flow import dis_flow, hch_descriptors, hch_flow, histogram_distance, prepare_frame, sample_markers
from twistcap.flow import _coherence_kernels as CK, _hch_kernels as HK, _lk_kernels as LK
from twistcap.flow import _surface_kernels as SK
from twistcap.flow.lk import surface_depth
from twistcap.flow.match import _fit_surfaces, _lift, describe_pixels
from twistcap.geometry import axis_angle_matrix, rigid
from twistcap.io import open_recording, read_color, read_depth
from twistcap.io.trajectory import read_trajectory_log
from twistcap.synth import Primitive, SynthTruth, render, rotation_about
from twistcap.synth.textures import patch_texture

from .conftest import shared_data

CAM = CameraModel(320, 240, 262.5, 262.5, 159.5, 119.5, depth_scale=5000.0)
TEXTURE = patch_texture(np.random.default_rng(5), (256, 256), n_colors=7, scale_px=10, max_saturation=70)


def textured_box_frame(T=np.eye(4), noise=0.0, seed=0):
    """A textured box ~0.9 m away, moved by the rigid T (camera frame), rendered exactly."""
    R0 = axis_angle_matrix(np.array([0.3, 1.0, 0.1]) / np.linalg.norm([0.3, 1.0, 0.1]), 0.5)
    pose = T @ rigid(R0, np.array([0.0, 0.0, 0.9]))
    box = Primitive("box", pose[:3, :3], pose[:3, 3], (0.15, 0.12, 0.1), texture=TEXTURE, texture_period_m=0.12)
    wall = Primitive("wall", np.eye(3), np.zeros(3), (2.0,), albedo=np.array([0.5, 0.5, 0.5]), static=True)
    result = render([wall, box], CAM, ray_map(CAM))
    rng = np.random.default_rng(seed)
    z = result.depth.copy()
    if noise:
        z = z + rng.normal(0, noise, z.shape).astype(np.float32) * z * z
    color = np.clip(result.color * 255, 0, 255).astype(np.uint8)
    return Frame(0, 0.0, color, depth_to_points(z, CAM)), result.labels == 2


# --- kernels == NumPy reference ---------------------------------------------------------------------
@pytest.mark.parametrize("hch", [HCHConfig(), HCHConfig(rings=1, distance="intersection"),
                                 HCHConfig(rings=3, color_space="hsv", distance="bhattacharyya", height_weight=2.0)])
def test_descriptor_kernel_matches_numpy_reference(hch, short_recording):
    rec = open_recording(short_recording)
    frame = rec.read(3)
    ff = prepare_frame(frame, rec.camera, hch)
    rng = np.random.default_rng(1)
    pixels = np.stack([rng.integers(0, 640, 300), rng.integers(0, 480, 300)], -1)
    desc, plane, valid = hch_descriptors(ff, pixels, hch)
    slots = describe_pixels(ff, pixels)
    assert valid.sum() > 40 and (~valid).sum() > 40  # both cases exercised (the noisy far wall, edges, holes)
    np.testing.assert_array_equal(ff.cache.ok[slots], valid)
    # (the kernel takes the covariance from raw moments about p: agreement to rounding, ~1e-7)
    np.testing.assert_allclose(ff.cache.store[slots][valid], desc[valid], atol=1e-6)
    np.testing.assert_allclose(ff.cache.planes[slots][valid], plane[valid], atol=1e-7)
    mode = int(HK.pack_params(hch)[HK.P_DIST])
    from twistcap.flow.hch import total_weight

    a, b = desc[valid][:20], desc[valid][20:40]
    ref = histogram_distance(a, b, hch)
    ker = [HK.distance(x, y, mode, total_weight(hch)) for x, y in zip(a, b)]
    np.testing.assert_allclose(ker, ref, atol=1e-12)


def test_depth_range_kernel_matches_numpy(rng):
    points = rng.normal(1.0, 0.1, (30, 40, 3)).astype(np.float32)
    points[rng.random((30, 40)) < 0.2] = np.nan
    us, vs = rng.integers(0, 40, 50), rng.integers(0, 30, 50)
    out = np.empty(50)
    HK.depth_range(points, us, vs, 2, out)
    for i in range(50):
        z = points[max(vs[i] - 2, 0):vs[i] + 3, max(us[i] - 2, 0):us[i] + 3, 2]
        assert out[i] == pytest.approx(np.nanmax(z) - np.nanmin(z) if np.isfinite(z).any() else 0.0)


def test_descriptor_is_normalised_and_invariant_to_turning_about_the_normal():
    # A fronto-parallel textured plane, and the same plane turned 40 degrees about the optical axis.
    z = np.full((240, 320), 0.8, np.float32)
    cam_points = depth_to_points(z, CAM)
    tex = (patch_texture(np.random.default_rng(2), (240, 320), scale_px=8) * 255).astype(np.uint8)
    M = cv2.getRotationMatrix2D((160, 120), 40, 1.0)
    turned = cv2.warpAffine(tex, M, (320, 240), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    hch = HCHConfig()
    a = prepare_frame(Frame(0, 0.0, tex, cam_points), CAM, hch)
    b = prepare_frame(Frame(1, 0.0, turned, cam_points), CAM, hch)
    centre = np.array([[160, 120]])
    da, _, va = hch_descriptors(a, centre, hch)
    db, _, vb = hch_descriptors(b, centre, hch)
    assert va[0] and vb[0]
    per_ring = hch.height_bins + hch.lightness_bins + 2 * hch.chroma_bins
    assert da[0, :hch.height_bins].sum() == pytest.approx(hch.height_weight)  # each histogram sums to its weight
    assert da[0, hch.height_bins:per_ring].sum() == pytest.approx(3.0)
    same = histogram_distance(da[0], db[0], hch)
    others = hch_descriptors(b, np.array([[160 + dx, 120 + dy] for dx, dy in ((8, 0), (0, 8), (-8, 0), (0, -8))]),
                             hch)[0]
    assert same < 0.35 * min(histogram_distance(da[0], o, hch) for o in others)


# --- flows -----------------------------------------------------------------------------------------------
@settings(max_examples=12, deadline=None)
@given(angle=st.floats(-3.0, 3.0), ax=st.floats(-1, 1), ay=st.floats(-1, 1), tx=st.floats(-0.005, 0.005),
       ty=st.floats(-0.005, 0.005), tz=st.floats(-0.005, 0.005))
def test_rigid_motion_of_a_textured_surface_gives_that_motion(angle, ax, ay, tx, ty, tz):
    # Turn the box about an axis through its centre, then shift it: every point moves less than the search
    # radius (a displacement beyond it cannot be found without a prediction).
    axis = np.array([ax, ay, 1.0])
    T = rotation_about(axis, np.array([0.0, 0.0, 0.9]), np.radians(angle))
    T[:3, 3] += [tx, ty, tz]
    fa, mask = textured_box_frame()
    fb, _ = textured_box_frame(T)
    config = replace(FlowConfig(), search_radius_m=0.025)
    ffa, ffb = prepare_frame(fa, CAM, config.hch), prepare_frame(fb, CAM, config.hch)
    pixels = sample_markers(ffa, mask, config)
    flow = hch_flow(ffa, ffb, pixels, CAM, config)
    assert flow.valid.mean() > 0.6
    true = flow.start @ T[:3, :3].T + T[:3, 3] - flow.start
    err = np.linalg.norm(flow.vectors - true, axis=1)[flow.valid]
    assert np.median(err) < 0.0006 and np.percentile(err, 90) < 0.0015  # 1 px = 3.4 mm here


def test_the_forward_and_backward_runs_averaged_halve_the_end_pixels_noise():
    """Lucas-Kanade's backward run (from the end back to frame a) is a second measurement of the same motion:
    the end moved back by half the forward-backward distance has its two runs' errors averaged. With colour noise
    in both frames the ends' pixel error falls from 0.29 px rms to 0.18 (measured)."""
    T = rotation_about(np.array([0.2, 1.0, 0.3]), np.array([0.0, 0.0, 0.9]), np.radians(2.0))
    T[:3, 3] += [0.002, -0.001, 0.0]
    errors = {}
    for average in (False, True):
        config = replace(FlowConfig(), lk_fb_average="on" if average else "off", lk_fb_tolerance_px=2.0,
                         coherence_px=0.0)
        err = []
        for seed in range(3):
            rng = np.random.default_rng(seed)
            frames = []
            for pose in (np.eye(4), T):
                frame, mask = textured_box_frame(pose)
                noisy = np.clip(frame.color + rng.normal(0, 6.0, frame.color.shape), 0, 255).astype(np.uint8)
                frames.append((Frame(0, 0.0, noisy, frame.points), mask))
            (fa, mask), (fb, _) = frames
            ffa, ffb = prepare_frame(fa, CAM, config.hch), prepare_frame(fb, CAM, config.hch)
            pixels = sample_markers(ffa, mask, config)
            flow = hch_flow(ffa, ffb, pixels, CAM, config, motion=T)
            X = fa.points[pixels[:, 1], pixels[:, 0]].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            true_px = np.stack([CAM.fx * X[:, 0] / X[:, 2] + CAM.cx, CAM.fy * X[:, 1] / X[:, 2] + CAM.cy], axis=1)
            err.append(np.linalg.norm(flow.end_px - true_px, axis=1)[flow.valid])
        errors[average] = float(np.sqrt(np.mean(np.concatenate(err) ** 2)))
    assert errors[False] > 0.05  # the noise shows
    assert errors[True] < 0.8 * errors[False], errors


def test_no_motion_gives_zero_flow():
    fa, mask = textured_box_frame(noise=0.0015, seed=1)
    fb, _ = textured_box_frame(noise=0.0015, seed=2)  # same scene, new noise
    config = FlowConfig()
    ffa, ffb = prepare_frame(fa, CAM, config.hch), prepare_frame(fb, CAM, config.hch)
    flow = hch_flow(ffa, ffb, sample_markers(ffa, mask, config), CAM, config)
    assert np.median(np.linalg.norm(flow.vectors[flow.valid], axis=1)) < 0.0007


def test_sampling_spacing_texture_and_region():
    fa, mask = textured_box_frame()
    config = replace(FlowConfig(), spacing_px=5, max_markers=1000)
    ff = prepare_frame(fa, CAM, config.hch)
    px = sample_markers(ff, mask, config)
    assert len(px) > 50 and mask[px[:, 1], px[:, 0]].all()
    cells = set(map(tuple, px // 5))
    assert len(cells) == len(px)  # at most one marker per 5x5 cell
    flat = Frame(0, 0.0, np.full_like(fa.color, 120), fa.points)  # no colour texture, flat faces: nothing to track
    assert len(sample_markers(prepare_frame(flat, CAM, config.hch), mask, config)) < 0.1 * len(px)
    assert len(sample_markers(ff, np.zeros_like(mask), config)) == 0


def test_texture_scores_at_a_boxs_border_are_the_images_own():
    """A link's box cuts through the sleeve's print. Scored on the crop alone, OpenCV mirrored the image at the
    crop's edge and a straight edge there became a chevron, a corner: on the two-arm scene's first frame a
    border pixel scored 88 against the forearm's 46 inside, and the sampling floor, relative to the best score,
    rose with it."""
    from twistcap.flow.sample import texture_score

    H, W = 60, 80
    v, u = np.mgrid[0:H, 0:W]
    edge = 1.0 / (1.0 + np.exp(-(u + 0.5 * v - 45.0) / 2.0))  # one straight, oblique, soft edge: no corner
    light = np.rint(40 + 160 * edge).astype(np.uint8)
    colors = np.stack([light, np.full_like(light, 128), np.full_like(light, 128)], axis=-1)
    ff = types.SimpleNamespace(colors=colors, points=np.zeros((H, W, 3), np.float32))
    whole = texture_score(ff, (0, W, 0, H))
    u0, u1, v0, v1 = 20, 50, 10, 40  # a box whose borders cross the edge
    np.testing.assert_allclose(texture_score(ff, (u0, u1, v0, v1)), whole[v0:v1, u0:u1], rtol=1e-4, atol=1e-4)
    crop_alone = cv2.cornerMinEigenVal(light[v0:v1, u0:u1].astype(np.float32) / 255.0, 5, 3) / 5e-4
    assert crop_alone.max() > 5 * whole[v0:v1, u0:u1].max()  # what the crop alone made of it


def _forearm_pairs(path, pairs):
    rec, truth = open_recording(path), SynthTruth(path)
    for a, b in pairs:
        fa, fb = rec.read(a), rec.read(b)
        labels = truth.labels(a)
        for side in "RL":
            yield rec, truth, a, b, fa, fb, labels == truth.primitive_names.index(f"{side}_forearm") + 1


def test_synthetic_forearm_flows_meet_the_accuracy_figures(marker_recording):
    config = replace(FlowConfig(), search_radius_m=0.02)  # unmoved prediction: the search covers the motion
    epe_hch, epe_dis, accepted = [], [], []
    for rec, truth, a, b, fa, fb, mask in _forearm_pairs(marker_recording, [(5, 6), (30, 31)]):
        ffa, ffb = prepare_frame(fa, rec.camera, config.hch), prepare_frame(fb, rec.camera, config.hch)
        px = sample_markers(ffa, mask, config)
        start, end = truth.flow(a, b, px, rec.camera)
        flow = hch_flow(ffa, ffb, px, rec.camera, config)
        epe_hch.append(np.linalg.norm(flow.vectors - (end - start), axis=1)[flow.valid])
        accepted.append(flow.valid.sum())
        dis = dis_flow(fa, fb, px)
        epe_dis.append(np.linalg.norm(dis.vectors - (end - start), axis=1)[dis.valid])
    hch, dis = np.concatenate(epe_hch), np.concatenate(epe_dis)
    # Depth noise correlated over 2 px (the default): the neighbourhood planes average fewer independent errors
    # than with per-pixel noise (0.6 mm median there, 99 % under 3 mm).
    assert np.median(hch) <= 0.002 and (hch < 0.003).mean() >= 0.75
    assert min(accepted) >= 100
    assert np.median(hch) < 0.7 * np.median(dis)  # the baseline's raw depths are noisier


def test_real_icl_pair_hch_no_worse_than_dis():
    root = shared_data("rgbd", "icl_nuim_livingroom1")
    cam = CameraModel(640, 480, 525.0, 525.0, 319.5, 239.5, depth_scale=1000.0)
    poses = read_trajectory_log(root / "trajectory.log")
    assert poses.shape == (5, 4, 4)
    fa, fb = (Frame(i, 0.0, read_color(root / "color" / f"{i:05d}.jpg"),
                    depth_to_points(read_depth(root / "depth" / f"{i:05d}.png"), cam)) for i in (1, 2))
    T = np.linalg.inv(poses[2]) @ poses[1]
    config = replace(FlowConfig(), search_radius_m=0.045, max_markers=400, spacing_px=8,
                     hch=replace(FlowConfig().hch, radius_m=0.03))
    ffa, ffb = prepare_frame(fa, cam, config.hch), prepare_frame(fb, cam, config.hch)
    mask = np.zeros((480, 640), bool)
    mask[20:-20, 20:-20] = True
    px = sample_markers(ffa, mask, config)
    res = {}
    for name, flow in (("hch", hch_flow(ffa, ffb, px, cam, config)), ("dis", dis_flow(fa, fb, px))):
        true = flow.start @ T[:3, :3].T + T[:3, 3] - flow.start
        res[name] = (np.median(np.linalg.norm(flow.vectors - true, axis=1)[flow.valid]), flow.valid.mean())
    assert res["hch"][1] > 0.25
    assert res["hch"][0] <= res["dis"][0]


@pytest.mark.parametrize("tilt_deg", [0.0, 45.0, 60.0])
def test_flow_ends_are_lifted_onto_a_plane_fitted_along_the_rays(tilt_deg):
    """A flow's end lies where its viewing ray meets the plane of the neighbourhood: exactly on a noise-free plane,
    and without bias under the sensor's depth noise (sigma_z = 0.0015 z^2, along the rays) at an edge of a
    plane turned away from the camera, where a principal-axes plane through the cut neighbourhood's centroid
    read the depth 0.17-0.20 mm far at 45-60 deg (that fit takes the noise as across the plane, and tilts it)."""
    fx, size = 525.0, 120
    v, u = np.mgrid[:size, :size].astype(np.float64)
    rx, ry = (u - size / 2) / fx, (v - size / 2) / fx
    t = np.radians(tilt_deg)
    true_z = 1.0 / (1.0 - np.tan(t) * rx)  # the plane z = 1 + tan(t) x, through (0, 0, 1)
    true_z[:, size // 2 + 4:] = np.nan  # cut 4 px to the right of the pixels lifted
    px = np.stack([np.full(80, size // 2 + 2), np.arange(20, 100)], 1)
    rays = np.stack([rx[px[:, 1], px[:, 0]] + 0.3 / fx, ry[px[:, 1], px[:, 0]] - 0.2 / fx], 1)  # sub-pixel
    expected = 1.0 / (1.0 - np.tan(t) * rays[:, 0])
    hch = HCHConfig()

    def lifted(z):
        points = np.stack([rx * z, ry * z, z], -1).astype(np.float32)
        return _lift(types.SimpleNamespace(points=points, fx=fx), px, rays, hch)

    exact = lifted(true_z)
    np.testing.assert_allclose(exact[:, :2] / exact[:, 2:], rays, atol=1e-12)
    np.testing.assert_allclose(exact[:, 2], expected, atol=2e-6)  # float32 points
    rng = np.random.default_rng(0)
    errors = [lifted(true_z * (1 + 0.0015 * true_z * rng.standard_normal(true_z.shape)))[:, 2] - expected
              for _ in range(30)]
    assert abs(np.mean(errors)) < 1.2e-4  # measured: 0.03-0.10 mm (towards the camera)


def _cylinder_points(fx: float = 525.0, radius: float = 0.04, depth: float = 1.0, size: int = 160) -> np.ndarray:
    """Point map (H, W, 3) of a vertical cylinder (axis through (0, y, depth)) seen by a pinhole camera; NaN off it."""
    v, u = np.mgrid[:size, :size].astype(np.float64)
    rx, ry = (u - size / 2) / fx, (v - size / 2) / fx
    # ray (rx, ry, 1) t meets (x)^2 + (z - depth)^2 = radius^2: the nearer root
    a, b, c = rx ** 2 + 1, -2 * depth, depth ** 2 - radius ** 2
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
    return np.stack([rx * t, ry * t, t], axis=-1)


# the descriptor's neighbourhood, to 60 deg round the flank; Lucas-Kanade's warp surface (every other pixel of 24 mm),
# to 35 deg: further round it reaches the silhouette (45 deg: 0.5 mm, 60 deg: 3 mm; all pixels 0.2 and 0.8 mm)
@pytest.mark.parametrize("radius, step, reach_px", [(0.012, 1, 20), (0.024, 2, 13)])
def test_the_warp_surface_follows_a_limb_curving_away_where_a_plane_does_not(radius, step, reach_px):
    """A window at a limb's flank sees the surface curve away from its plane: the quadric fitted to the
    neighbourhood puts each window pixel's depth on the cylinder (within 0.1 mm), where the plane is off by
    about 2 mm at the window's rim; kernel and NumPy reference agree."""
    points, fx, size = _cylinder_points(), 525.0, 160
    us = np.arange(size // 2, size // 2 + reach_px, 3)  # from facing the camera round the flank
    px = np.stack([us, np.full(len(us), size // 2)], axis=1)
    rays = np.stack([(px[:, 0] - size / 2) / fx, (px[:, 1] - size / 2) / fx], axis=1)
    surfaces, lifted = _fit_surfaces(types.SimpleNamespace(points=points, fx=fx), px,
                                     HCHConfig(radius_m=radius, min_points=10), rays, step)
    np.testing.assert_allclose(lifted[:, :2] / lifted[:, 2:], rays, atol=1e-12)  # on its ray, near the surface:
    np.testing.assert_allclose(lifted[:, 2], points[px[:, 1], px[:, 0], 2], atol=1e-3 * (radius / 0.012) ** 2)  # sagitta
    assert np.isfinite(surfaces).all()
    worst_quadric = worst_plane = 0.0
    for (u, v), s in zip(px, surfaces):
        du, dv = np.meshgrid(np.arange(-5, 6), np.arange(-5, 6))
        x, y = (u + du.ravel()).astype(int), (v + dv.ravel()).astype(int)
        true = points[y, x, 2]
        near = np.isfinite(true) & (np.linalg.norm(points[y, x] - points[v, u], axis=1) < radius)
        rays = np.stack([(x - size / 2) / fx, (y - size / 2) / fx, np.ones(len(x))], axis=1)[near]
        quadric = surface_depth(s, rays)
        kernel = np.array([SK.ray_depth(s, r[0], r[1]) for r in rays])
        np.testing.assert_allclose(kernel, quadric, atol=1e-9)
        plane = (s[:3] @ s[3:6]) / (rays @ s[3:6])
        worst_quadric = max(worst_quadric, np.max(np.abs(quadric - true[near])))
        worst_plane = max(worst_plane, np.max(np.abs(plane - true[near])))
    assert worst_quadric < 1e-4  # measured: 0.008 mm (12 mm), 0.07 mm (24 mm, every other pixel)
    assert worst_plane > 1e-3  # measured: 1.7 mm, 2.0 mm


def test_lucas_kanade_kernels_match_numpy_reference(marker_recording):
    from twistcap.flow.lk import gradients, masked_lk_reference

    rec, truth = open_recording(marker_recording), SynthTruth(marker_recording)
    fa, fb = rec.read(3), rec.read(4)
    config = FlowConfig()
    ffa, ffb = prepare_frame(fa, rec.camera, config.hch), prepare_frame(fb, rec.camera, config.hch)
    mask = truth.labels(3) == truth.primitive_names.index("R_forearm") + 1
    px = sample_markers(ffa, mask, config)[:60]
    start, end = truth.flow(3, 4, px, rec.camera)
    from twistcap.calib import project

    init = project(end, rec.camera) + 0.6
    T, I = ffa.lightness_f32, ffb.lightness_f32
    ref, ok_ref = masked_lk_reference(T, I, ffa.points, px, init, 6, 0.012, 12, 0.01, 1.0)
    gx, gy = gradients(T)
    out, ok = np.empty((len(px), 2)), np.zeros(len(px), bool)
    k = np.array([rec.camera.fx, rec.camera.fy, rec.camera.cx, rec.camera.cy])
    surfaces = _fit_surfaces(ffa, px, config.hch, ffa.rays[px[:, 1], px[:, 0]])[0]
    plain = (np.eye(4), k, surfaces, False, False)
    LK.masked_lk(T, gx, gy, I, ffa.points, px.astype(np.int64), init, 6, 0.012, 12, 0.01, 1.0, out, ok, False, *plain)
    assert ok.sum() > 40
    np.testing.assert_array_equal(ok, ok_ref)
    np.testing.assert_allclose(out[ok], ref[ok], atol=1e-6)
    ref_s, ok_s_ref = masked_lk_reference(T, I, ffa.points, px, init, 6, 0.012, 12, 0.01, 1.0, symmetric=True)
    out_s, ok_s = np.empty((len(px), 2)), np.zeros(len(px), bool)
    LK.masked_lk(T, gx, gy, I, ffa.points, px.astype(np.int64), init, 6, 0.012, 12, 0.01, 1.0, out_s, ok_s, True,
                *plain)
    np.testing.assert_array_equal(ok_s, ok_s_ref)
    np.testing.assert_allclose(out_s[ok_s], ref_s[ok_s], atol=1e-6)
    assert ok_s.sum() > 30 and not np.allclose(out_s[ok & ok_s], out[ok & ok_s])
    # Warped (the forearm's true motion between the frames) and contrast-normalised windows: the twins agree too.
    motion = _body_motion(truth, "R_FOREARM", 3, 4)
    ref_w, ok_w_ref = masked_lk_reference(T, I, ffa.points, px, init, 6, 0.012, 12, 0.01, 1.0, symmetric=True,
                                          motion=motion, intrinsics=k, gain=True, surfaces=surfaces)
    out_w, ok_w = np.empty((len(px), 2)), np.zeros(len(px), bool)
    LK.masked_lk(T, gx, gy, I, ffa.points, px.astype(np.int64), init, 6, 0.012, 12, 0.01, 1.0, out_w, ok_w, True,
                motion, k, surfaces, True, True)
    np.testing.assert_array_equal(ok_w, ok_w_ref)
    # Each run stops once a step is below 0.01 px; the twins' rounding can let one take a step more (9e-5 px on
    # 2 of these 98 coordinates), so they agree to a tenth of that step, not to the last digit.
    np.testing.assert_allclose(out_w[ok_w], ref_w[ok_w], atol=1e-3)
    assert ok_w.sum() > 30 and not np.allclose(out_w[ok_w & ok_s], out_s[ok_w & ok_s])
    # converges onto the true end point
    assert np.median(np.linalg.norm(out[ok] - project(end, rec.camera)[ok], axis=1)) < 0.3


def _body_motion(truth, body: str, a: int, b: int) -> np.ndarray:
    """The true 4x4 motion of a synthetic body from frame a to b (camera frame)."""
    k = truth.body_names.index(body)
    return truth.body_poses[b, k] @ np.linalg.inv(truth.body_poses[a, k])


def test_warped_windows_read_the_whole_of_the_twists_image_motion(tmp_path):
    """A twisting limb's image motion varies across a Lucas-Kanade window. A translating window cut by the surface
    mask at a flank reads the inner, faster motion; mirrored masks read more of it; windows that follow the
    predicted motion (the RGB-D default, ``lk_warp``) read it within 6 %, at the fastest twist of the benchmark.
    (What the warp is for, the twist read true, is pinned in tests/test_twist.py on a noise-free render.)"""
    from twistcap.calib import project

    from tests.conftest import make_recording

    path = make_recording(tmp_path, "fast", frames=3, **{"parametric.twist_hz": 1.0})
    slopes = {}
    for name, changes in (("surface", {"lk_mask": "surface", "lk_warp": False}),
                          ("symmetric", {"lk_mask": "symmetric", "lk_warp": False}),
                          ("warped", {"lk_mask": "symmetric", "lk_warp": True})):
        config = replace(FlowConfig(), **changes)
        true_parts, measured_parts = [], []
        for rec, truth, a, b, fa, fb, mask in _forearm_pairs(path, [(0, 1), (1, 2)]):
            ffa, ffb = prepare_frame(fa, rec.camera, config.hch), prepare_frame(fb, rec.camera, config.hch)
            px = sample_markers(ffa, mask, config)
            _, end = truth.flow(a, b, px, rec.camera)
            side = "R" if mask[px[0, 1], px[0, 0]] and truth.labels(a)[px[0, 1], px[0, 0]] == \
                truth.primitive_names.index("R_forearm") + 1 else "L"
            motion = _body_motion(truth, f"{side}_FOREARM", a, b)
            flow = hch_flow(ffa, ffb, px, rec.camera, config, predicted=end, motion=motion)
            ok = flow.valid & np.isfinite(end).all(axis=1)
            true_motion = project(end[ok], rec.camera) - flow.start_px[ok]
            A = np.column_stack([np.ones(ok.sum()), flow.start_px[ok] - flow.start_px[ok].mean(axis=0)])
            # the affine part (a swing's) taken out of both: what is left is the twist's share of the motion
            affine = A @ np.linalg.lstsq(A, true_motion, rcond=None)[0]
            true_parts.append(true_motion - affine)
            measured_parts.append(flow.end_px[ok] - flow.start_px[ok] - affine)
        t, m = np.concatenate(true_parts), np.concatenate(measured_parts)
        slopes[name] = float(np.sum(m * t) / np.sum(t * t))
    # measured here (14 deg/frame, correlated depth noise): 0.83 (surface), 0.95 (symmetric), 0.94 (warped; 0.98
    # when warped on the plane, which reads the whole twist 2 % short: docs/history.md, 2026-12-17)
    assert slopes["surface"] < 0.9 < slopes["symmetric"]
    assert 0.93 < slopes["warped"] < 1.06


def test_masked_backward_check_keeps_the_flows_of_a_fast_turning_forearm(tmp_path):
    """At 14 deg/frame of twist OpenCV's unmasked backward run drifts at the limb's flanks and the forward-
    backward test drops good flows; the masked backward run (default) keeps many more, and accurate ones."""
    from tests.conftest import make_recording

    path = make_recording(tmp_path, "fast", frames=3, **{"parametric.twist_hz": 1.0})
    rng = np.random.default_rng(5)
    counts, errors = {}, {}
    for check in ("masked", "pyramid"):
        config = replace(FlowConfig(), lk_back_check=check)
        counts[check], errors[check] = [], []
        for rec, truth, a, b, fa, fb, mask in _forearm_pairs(path, [(0, 1)]):
            assert abs(truth.twist_increments_deg["R_FOREARM"][1]) > 12
            ffa, ffb = prepare_frame(fa, rec.camera, config.hch), prepare_frame(fb, rec.camera, config.hch)
            px = sample_markers(ffa, mask, config)
            start, end = truth.flow(a, b, px, rec.camera)
            # The tracker's prediction is good to about a millimetre (the last rate, the markers' motion).
            predicted = np.where(np.isfinite(end), end + rng.normal(0, 0.001, end.shape), start)
            flow = hch_flow(ffa, ffb, px, rec.camera, config, predicted=predicted)
            ok = flow.valid & np.isfinite(end).all(axis=1)
            counts[check].append(ok.sum())
            errors[check].append(np.linalg.norm(flow.vectors - (end - start), axis=1)[ok])
    # measured: about 120 + 200 flows against 15 + 40; median error 1.9 mm under the default (correlated) depth
    # noise, 0.8 mm with per-pixel noise (the forward run is the same: only the accepted set differs).
    assert sum(counts["masked"]) > 2 * sum(counts["pyramid"])
    masked = np.concatenate(errors["masked"])
    assert np.median(masked) <= 0.0025 and (masked < 0.004).mean() >= 0.75


def test_neighbour_coherence_kernel_matches_numpy(rng):
    """The coherence check's kernel: each vector's distance from the per-component median of its k nearest
    other points' vectors (brute force, as a reference)."""
    points = rng.normal(size=(60, 3))
    vectors = rng.normal(size=(60, 2))
    k = 6
    out = np.empty(60)
    CK.neighbour_median_residuals(points, vectors, k, out)
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    np.fill_diagonal(d, np.inf)
    nearest = np.argsort(d, axis=1)[:, :k]
    expected = np.linalg.norm(vectors - np.median(vectors[nearest], axis=1), axis=1)
    np.testing.assert_allclose(out, expected, atol=1e-9)


def test_gradients_are_central_differences_with_replicated_edges():
    from twistcap.flow.lk import gradients

    image = np.random.default_rng(3).integers(0, 256, (7, 9)).astype(np.float32)
    padded = np.pad(image, 1, mode="edge")
    gx, gy = gradients(image)
    np.testing.assert_array_equal(gx, 0.5 * (padded[1:-1, 2:] - padded[1:-1, :-2]))
    np.testing.assert_array_equal(gy, 0.5 * (padded[2:, 1:-1] - padded[:-2, 1:-1]))
    assert gx.dtype == gy.dtype == np.float32
