"""The synthetic renderer: determinism, self-consistent ground truth, sensor effects, motion sources."""

import csv

import numpy as np
import pytest

from twistcap import InputError
from twistcap.calib import project, unproject
from twistcap.synth.config import load_synth_config
from twistcap.io import open_recording
from twistcap.synth import SynthTruth, build_motion, motion_from_c3d, synthesize
from twistcap.synth.scene import FOREARM_SEMI_AXES

from .conftest import HALF_SIZE, make_recording, shared_data


def test_same_seed_same_recording(tmp_path):
    a = make_recording(tmp_path, "a", cached=False, frames=2, seed=7, **HALF_SIZE)
    b = make_recording(tmp_path, "b", cached=False, frames=2, seed=7, **HALF_SIZE)
    c = make_recording(tmp_path, "c", cached=False, frames=2, seed=8, **HALF_SIZE)
    fa, fb, fc = (open_recording(p).read(1) for p in (a, b, c))
    assert np.array_equal(fa.color, fb.color)
    np.testing.assert_array_equal(fa.points, fb.points)
    assert not np.array_equal(fa.color, fc.color)


def test_the_render_cache_keeps_one_render_per_configuration(tmp_path):
    from twistcap.synth.cache import cached_recording

    a = cached_recording(tmp_path, "s", frames=2, seed=7, **HALF_SIZE)
    stamp = (a / "color" / "000000.png").stat().st_mtime_ns
    assert cached_recording(tmp_path, "s", frames=2, seed=7, **HALF_SIZE) == a  # served, not rendered again
    assert (a / "color" / "000000.png").stat().st_mtime_ns == stamp
    b = cached_recording(tmp_path, "s", frames=2, seed=8, **HALF_SIZE)
    assert b != a and not np.array_equal(open_recording(a).read(0).color, open_recording(b).read(0).color)
    fresh = make_recording(tmp_path, "fresh", cached=False, frames=2, seed=7, **HALF_SIZE)
    np.testing.assert_array_equal(open_recording(a).read(1).points, open_recording(fresh).read(1).points)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([a.name, b.name, "fresh"])  # no scratch left
    # a benchmark's name stands for one scene: its new render replaces the old one, and no other name's
    c = cached_recording(tmp_path, "s", one_per_name=True, frames=2, seed=9, **HALF_SIZE)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([c.name, "fresh"])



def test_the_render_key_follows_the_renderers_code_not_its_comments(tmp_path):
    import shutil
    from pathlib import Path

    import twistcap
    from twistcap.synth.cache import render_key

    package = tmp_path / "twistcap"
    shutil.copytree(Path(twistcap.__file__).parent, package, ignore=shutil.ignore_patterns("__pycache__"))
    key = render_key({"frames": 2}, package)
    assert render_key({"frames": 3}, package) != key
    render = package / "synth" / "render.py"
    source = render.read_text(encoding="utf-8")
    render.write_text("# a comment\n" + source + "\n\n# another one\n", encoding="utf-8")
    assert render_key({"frames": 2}, package) == key
    render.write_text(source + "\nEXTRA = 1\n", encoding="utf-8")
    assert render_key({"frames": 2}, package) != key

def test_marker_pixels_centroid_lies_within_radius_of_true_centre(short_recording):
    rec, truth = open_recording(short_recording), SynthTruth(short_recording)
    r = 0.02
    for f in (0, 11):
        labels, depth = truth.labels(f), truth.depth(f)
        for k, name in enumerate(truth.marker_names):
            v, u = np.nonzero(labels == truth.primitive_names.index(name) + 1)
            assert len(u) == truth.marker_n_px[f, k] > 100
            pts = unproject(np.stack([u, v], -1).astype(float), depth[v, u], rec.camera)
            centre = truth.marker_centres[f, k]
            assert np.abs(np.linalg.norm(pts - centre, axis=1) - r).max() < 1e-4  # pixels lie on the sphere
            offset = np.linalg.norm(pts.mean(axis=0) - centre)
            assert offset < r
            assert offset == pytest.approx(2 * r / 3, abs=0.0015)  # the visible-cap bias the tracker corrects


def test_truth_flow_lands_on_the_same_material_point(short_recording):
    rec, truth = open_recording(short_recording), SynthTruth(short_recording)
    a, b = 4, 6
    body = truth.body_names.index("R_FOREARM")
    labels = truth.labels(a)
    v, u = np.nonzero(truth.body_of_label(labels) == body)
    start, end = truth.flow(a, b, np.stack([u, v], -1), rec.camera)
    assert np.median(np.linalg.norm(end - start, axis=1)) > 0.002  # the forearm really moves
    q = project(end, rec.camera)
    qi = np.rint(q).astype(int)
    depth_b = truth.depth(b)[qi[:, 1], qi[:, 0]]
    visible = np.abs(depth_b - end[:, 2]) < 0.003
    assert visible.mean() > 0.8
    same_body = truth.body_of_label(truth.labels(b))[qi[:, 1], qi[:, 0]] == body
    assert same_body[visible].mean() > 0.99
    inv_a = np.linalg.inv(truth.body_poses[a, body])
    inv_b = np.linalg.inv(truth.body_poses[b, body])
    material_a = start @ inv_a[:3, :3].T + inv_a[:3, 3]
    seen_b = unproject(q, depth_b, rec.camera)
    material_b = seen_b @ inv_b[:3, :3].T + inv_b[:3, 3]
    err = np.linalg.norm(material_a - material_b, axis=1)[visible & same_body]
    assert np.median(err) < 0.0005 and np.percentile(err, 90) < 0.0015  # within the pixel footprint


def test_parametric_twist_truth_matches_the_sinusoid(short_recording):
    truth = SynthTruth(short_recording)
    cfg = load_synth_config(None).parametric
    t = np.arange(truth.n_frames) / truth.fps
    expected = cfg.twist_amplitude_deg * np.sin(2 * np.pi * cfg.twist_hz * t + np.radians(cfg.twist_phase_deg))
    np.testing.assert_allclose(truth.twist_deg("R_FOREARM"), expected - expected[0], atol=1e-6)


def test_markers_sit_on_the_skin_outside_the_limb(short_recording):
    truth = SynthTruth(short_recording)
    for side in "RL":
        for joint in ("ELBOW", "WRIST"):
            k = truth.marker_names.index(f"{side}_{joint}")
            d = np.linalg.norm(truth.marker_centres[:, k] - truth.joints[f"{side}_{joint}"], axis=1)
            assert np.all(d > max(FOREARM_SEMI_AXES["elliptic"]) + 0.02)
            assert np.all(d < 0.08)  # a few centimetres off the joint centre, not floating away


def test_hidden_marker_and_sensor_effects(tmp_path):
    path = make_recording(tmp_path, "hide", cached=False, frames=8, hide=[{"marker": "L_WRIST", "start": 2, "stop": 5}],
                          **{"sensor.gain_amplitude": 0.3})
    truth = SynthTruth(path)
    k = truth.marker_names.index("L_WRIST")
    assert list(truth.marker_n_px[:, k] == 0) == [False, False, True, True, True, False, False, False]
    rec = open_recording(path)
    frames = list(rec)
    # Lighting: gain 1 + 0.3 sin(2 pi t / T) -> brightest near a quarter of the sequence.
    means = [f.color.mean() for f in frames]
    assert means[2] > means[0] * 1.15 and means[6] < means[0] * 0.85
    # Depth noise sigma = k z^2 on the wall (2.75 m): about 11 mm.
    wall = truth.primitive_names.index("wall") + 1
    labels = truth.labels(3)
    err = (frames[3].depth - truth.depth(3))[(labels == wall) & np.isfinite(frames[3].depth)]
    z = np.nanmedian(truth.depth(3)[labels == wall])
    assert np.std(err) == pytest.approx(0.0015 * z * z, rel=0.1)
    # The default noise is correlated as a window-matching sensor's: a Gaussian of 2 px, exp(-1 / 16) = 0.94.
    assert _neighbour_correlation(frames[3].depth - truth.depth(3), labels == wall) > 0.85
    # Invalid depth at discontinuities: around each marker's silhouette.
    assert np.isnan(frames[0].depth).mean() > 0.005


def _neighbour_correlation(err: np.ndarray, region: np.ndarray) -> float:
    """Correlation of an error map with itself one pixel to the right, over ``region``."""
    a, b = err[:, :-1], err[:, 1:]
    both = region[:, :-1] & region[:, 1:] & np.isfinite(a) & np.isfinite(b)
    return float(np.corrcoef(a[both], b[both])[0, 1])


@pytest.mark.parametrize("sigma_px, low, high", [(0.0, -0.1, 0.1), (1.5, 0.8, 0.95)])
def test_depth_noise_correlation_keeps_sigma(tmp_path, sigma_px, low, high):
    # Window-matching sensors share errors between neighbouring pixels: the same sigma_z = k z^2 either way.
    path = make_recording(tmp_path, "corr", cached=False, frames=2, **{"sensor.depth_noise_correlation_px": sigma_px})
    truth = SynthTruth(path)
    frame = open_recording(path).read(1)
    wall = truth.labels(1) == truth.primitive_names.index("wall") + 1
    err = frame.depth - truth.depth(1)
    z = np.nanmedian(truth.depth(1)[wall])
    assert np.nanstd(err[wall]) == pytest.approx(0.0015 * z * z, rel=0.15)
    assert low < _neighbour_correlation(err, wall) < high  # a Gaussian of 1.5 px: exp(-1 / (4 * 1.5^2)) = 0.89


def test_sensor_settings_are_checked():
    with pytest.raises(InputError, match="sensor.depth_noise_correlation_px"):
        load_synth_config(None, **{"sensor.depth_noise_correlation_px": -1.0})
    with pytest.raises(InputError, match="sensor.hole_fraction"):
        load_synth_config(None, **{"sensor.hole_fraction": 1.5})


def test_csv_motion_reproduces_twist(tmp_path):
    cfg = load_synth_config(None, frames=20)
    motion = build_motion(cfg)
    arm = motion.arm("R")
    twist = np.cumsum(arm.twist_increments_deg())
    rows = []
    for t in range(motion.n_frames):
        row = {"time_s": t / motion.fps}
        for j, arr in (("SHOULDER", arm.shoulder), ("ELBOW", arm.elbow), ("WRIST", arm.wrist)):
            row.update({f"R_{j}_{a}": arr[t, i] for i, a in enumerate("xyz")})
        row["R_TWIST_deg"] = twist[t]
        rows.append(row)
    path = tmp_path / "motion.csv"
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    out = make_recording(tmp_path, "csv", cached=False, frames=20, motion="csv", motion_file=str(path))
    truth = SynthTruth(out)
    np.testing.assert_allclose(truth.twist_deg("R_FOREARM"), twist, atol=1e-6)
    assert "L_WRIST" not in truth.marker_names  # only the arm given in the CSV is rendered


def test_csv_motion_bad_input(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("time_s,R_SHOULDER_x\n0,1\n")
    with pytest.raises(InputError, match="side R is incomplete"):
        synthesize(tmp_path / "out", load_synth_config(None, motion="csv", motion_file=str(path)))
    assert not (tmp_path / "out").exists()


def test_motion_from_real_mocap_has_rigid_segments_and_twist():
    c3d = shared_data("mocap", "kinematics_tennis_serve.c3d")
    motion = motion_from_c3d(c3d, 60.0, start_s=0.0, duration_s=8.0)
    assert motion.n_frames == 481
    arm = motion.arm("R")
    for a, b in ((arm.shoulder, arm.elbow), (arm.elbow, arm.wrist)):
        lengths = np.linalg.norm(b - a, axis=1)
        assert lengths.std() < 1e-6 and 0.15 < lengths.mean() < 0.45
    rates = np.abs(arm.twist_increments_deg()) * 60.0
    assert rates.max() > 200.0  # a serve: several hundred degrees per second of forearm rotation
    assert np.all(arm.elbow[:, 2] > 0.5)  # in front of the camera


def test_the_sleeve_print_has_the_patch_size_asked_for():
    """sleeve_patch_m scales the print's patches: a coarse print has fewer patch edges along a texel row than a
    fine one (patches of 2.5 cm against 5 mm: about five times fewer); the default is the 1 cm print."""
    from twistcap.synth.textures import sleeve_print

    def edges_per_row(patch_m):
        texture = sleeve_print(np.random.default_rng(3), 1.0, patch_m)
        jumps = np.abs(np.diff(texture, axis=1)).sum(axis=2) > 0.1
        return jumps.sum(axis=1).mean()

    fine, default, coarse = edges_per_row(0.005), edges_per_row(0.01), edges_per_row(0.025)
    assert fine > 1.6 * default > 1.6 * 1.6 * coarse
    assert 3.5 < fine / coarse < 7.0


def test_a_tapered_forearm_is_thicker_at_the_elbow_than_at_the_wrist():
    """A cylinder of 32 mm radius and 26 cm along the image's x at 1.2 m, taper 0.4: 20 % wider than its middle
    at x = 0 and 20 % narrower at the far end."""
    from twistcap.calib import ray_map
    from twistcap.synth.render import Lighting, Primitive, render
    from twistcap.types import CameraModel

    camera = CameraModel(640, 480, 525.0, 525.0, 319.5, 239.5, depth_scale=5000.0)
    R = np.eye(3)  # local x along the camera's x
    start = np.array([-0.13, 0.0, 1.2])
    length, radius, taper = 0.26, 0.032, 0.4
    cylinder = Primitive("cylinder", R, start, (length, radius, radius), albedo=np.ones(3), taper=taper)
    out = render([cylinder], camera, ray_map(camera), lighting=Lighting())
    hit = out.labels == 1

    def width_px(x):  # the silhouette's height in pixels at local x
        u = int(round(camera.fx * (start[0] + x) / start[2] + camera.cx))
        return hit[:, u].sum()

    middle = width_px(length / 2)
    assert middle == pytest.approx(2 * radius * camera.fy / (start[2] - radius), rel=0.05)
    assert width_px(0.02) / middle == pytest.approx(1 + taper * (0.5 - 0.02 / length), abs=0.04)
    assert width_px(length - 0.02) / middle == pytest.approx(1 - taper * (0.5 - 0.02 / length), abs=0.04)
    with pytest.raises(InputError, match="forearm_taper: must be from 0"):
        load_synth_config(None, forearm_taper=0.9)


def test_bad_synth_config(tmp_path):
    with pytest.raises(InputError, match="frames: must be positive"):
        load_synth_config(None, frames=0)
    with pytest.raises(InputError, match="sleeve_patch_m: must be from 0.003 to 0.05 m"):
        load_synth_config(None, sleeve_patch_m=0.2)
    cfg = tmp_path / "s.toml"
    cfg.write_text("frames = 10\n[sensor]\ndepth_noise = 0.1\n")
    with pytest.raises(InputError, match=r"s.toml: sensor.depth_noise: unknown key|unknown key 'depth_noise'"):
        load_synth_config(cfg)
    with pytest.raises(InputError, match="unknown marker 'R_NOSE'"):
        synthesize(tmp_path / "o", load_synth_config(None, frames=2, hide=[{"marker": "R_NOSE", "start": 0,
                                                                             "stop": 1}]))


@pytest.mark.parametrize("profile, half_share", [("linear", 0.5), ("quadratic", 0.25)])
def test_a_twist_profile_turns_the_sleeve_along_the_forearm(profile, half_share):
    """The sleeve's twist from none at the elbow to the hand's at the wrist: half of it at mid-forearm when
    linear, a quarter when it grows as the square of the fraction; the truth's proximal twist is the elbow's."""
    from twistcap.synth.generate import build_motion, synth_camera
    from twistcap.synth.scene import SceneModel

    config = load_synth_config(None, frames=20, twist_profile=profile)
    scene = SceneModel(config, build_motion(config), synth_camera(config))
    for side, (fractions, angles) in scene.sleeve_profiles.items():
        wrist = np.radians(np.cumsum(scene.twist_increments_deg[f"{side}_FOREARM"]))
        assert np.abs(wrist).max() > np.radians(5)
        np.testing.assert_allclose(np.interp(0.5, fractions, angles[-1]), half_share * wrist[-1], atol=1e-9)
        np.testing.assert_allclose(angles[:, 0], 0.0)
        np.testing.assert_allclose(angles[:, -1], wrist, atol=1e-9)
