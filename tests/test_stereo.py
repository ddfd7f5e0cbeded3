"""Stereo: calibration (real chessboards), stereo.yaml, rectified SGBM recordings, synthetic stereo end to end."""

import glob

import cv2
import numpy as np
import pytest

from twistcap import InputError
from twistcap.calib.disparity import disparity, make_matcher
from twistcap.calib.stereo import (StereoCalibration, calibrate_stereo, epipolar_errors, find_corners, parse_board,
                                   read_stereo_yaml, write_stereo_yaml)
from twistcap.cli import main
from twistcap.config import StereoConfig, load_session_config
from twistcap.io import open_recording
from twistcap.io.images import read_gray
from twistcap.markers import MarkerTracker
from twistcap.synth import SynthTruth

from .conftest import make_recording, shared_data


@pytest.fixture(scope="module")
def chessboards():
    root = shared_data("stereo", "opencv_chessboards")
    return sorted(glob.glob(str(root / "left*.jpg"))), sorted(glob.glob(str(root / "right*.jpg")))


def test_calibration_of_real_rig_meets_the_figures(chessboards, tmp_path):
    left, right = chessboards
    calib = calibrate_stereo(left, right, (9, 6), 0.025, log=lambda m: None)
    assert calib.rms <= 0.5 and len(calib.views) >= 12
    assert calib.K1[0, 0] == pytest.approx(534.8, rel=0.01)  # OpenCV's own reference intrinsics for this set
    used = [(a, b) for a, b in zip(left, right) if a.split("/")[-1] in calib.views]
    epi = epipolar_errors(calib, [find_corners(read_gray(a), (9, 6)) for a, _ in used],
                          [find_corners(read_gray(b), (9, 6)) for _, b in used])
    assert np.median(epi) <= 0.5
    write_stereo_yaml(tmp_path / "stereo.yaml", calib)
    back = read_stereo_yaml(tmp_path / "stereo.yaml")
    for name in ("K1", "D1", "K2", "D2", "R", "R1", "P2", "Q"):
        np.testing.assert_allclose(getattr(back, name), np.asarray(getattr(calib, name)).reshape(
            getattr(back, name).shape), atol=1e-9)
    assert back.image_size == (640, 480) and back.rms == pytest.approx(calib.rms)


def test_calibration_bad_input(chessboards, tmp_path, capsys):
    left, right = chessboards
    with pytest.raises(InputError, match="board was found in 0 pair"):
        calibrate_stereo(left[:3], right[:3], (7, 5), 0.025, log=lambda m: None)
    with pytest.raises(InputError, match="pairs must match"):
        calibrate_stereo(left[:3], right[:2], (9, 6), 0.025)
    with pytest.raises(InputError, match="expected COLSxROWS"):
        parse_board("nine by six")
    assert main(["calibrate-stereo", "--left", str(tmp_path / "none*.jpg"), "--right", str(tmp_path / "x*.jpg"),
                 "--square", "0.025", "--out", str(tmp_path / "s.yaml")]) == 2
    assert "matched no images" in capsys.readouterr().err and not (tmp_path / "s.yaml").exists()


def test_stereo_yaml_minimal_fields_and_errors(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    calib = StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([[-0.1], [0], [0]]), (640, 480))
    fs = cv2.FileStorage(str(tmp_path / "stereo.yaml"), cv2.FILE_STORAGE_WRITE)
    for name in ("K1", "D1", "K2", "D2", "R", "T"):
        fs.write(name, np.asarray(getattr(calib, name), float))
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    back = read_stereo_yaml(tmp_path / "stereo.yaml")  # rectification computed
    assert back.Q is not None and back.baseline_m == pytest.approx(0.1)
    (tmp_path / "bad.yaml").write_text("%YAML:1.0\n---\nK1: 3\n")
    with pytest.raises(InputError, match="bad.yaml: K1 is not a matrix"):
        read_stereo_yaml(tmp_path / "bad.yaml")
    (tmp_path / "part.yaml").write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n")
    with pytest.raises(InputError, match="part.yaml: missing K1, D1, K2, D2, R, T"):
        read_stereo_yaml(tmp_path / "part.yaml")
    with pytest.raises(InputError, match="not found"):
        read_stereo_yaml(tmp_path / "nope.yaml")


def test_sgbm_beats_block_matching_on_real_pair():
    root = shared_data("stereo", "aloe")
    L, R = read_gray(root / "aloeL.jpg"), read_gray(root / "aloeR.jpg")
    L, R = cv2.pyrDown(L), cv2.pyrDown(R)  # half size keeps the test quick
    gt = cv2.pyrDown(cv2.imread(str(root / "aloeGT.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)) / 2
    known = gt > 1
    ours = disparity(make_matcher(StereoConfig(min_disparity=0, num_disparities=112)), L, R)
    bm = cv2.StereoBM_create(numDisparities=112, blockSize=15).compute(L, R).astype(np.float32) / 16
    bm[bm < 0] = np.nan

    def bad(d):
        return float(((np.abs(d - gt) > 1) | ~np.isfinite(d))[known].mean())
    assert bad(ours) < bad(bm)


@pytest.fixture(scope="module")
def stereo_recording(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("stereo"), "stereo", frames=8, stereo=True)


def test_synthetic_stereo_recording_and_marker_triangulation(stereo_recording):
    rec = open_recording(stereo_recording)
    assert rec.kind == "stereo" and rec.stereo_q is not None and len(rec) == 8
    truth = SynthTruth(stereo_recording)
    config = load_session_config(stereo_recording / "markers.toml")
    tracker = MarkerTracker(config, rec.camera, stereo_q=rec.stereo_q)
    errors = []
    for i, frame in enumerate(rec):
        assert frame.right is not None and frame.right.shape == frame.color.shape
        z_true = truth.depth(i)
        z = frame.depth
        both = np.isfinite(z) & np.isfinite(z_true) & (z_true < 2.0)
        assert both.mean() > 0.1 and np.median(np.abs(z[both] - z_true[both])) < 0.01  # dense depth from SGBM
        for k, o in enumerate(tracker.update(frame)):
            if o.tracked:
                errors.append(np.linalg.norm(o.position - truth.marker_centres[i, k]))
    assert np.sqrt(np.mean(np.square(errors))) < 0.003


def test_stereo_recording_bad_input(stereo_recording, tmp_path):
    import shutil

    copy = tmp_path / "s"
    shutil.copytree(stereo_recording, copy)
    (copy / "right" / "000003.png").unlink()
    with pytest.raises(InputError, match="no matching right image"):
        open_recording(copy)
    (copy / "stereo.yaml").unlink()
    with pytest.raises(InputError, match="stereo calibration not found"):
        open_recording(copy)


def test_slanted_stereo_lucas_kanade_finds_the_true_disparity(stereo_recording):
    """The flow-end depth refinement: sub-pixel disparity on the forearms, kernel equal to its NumPy twin,
    better than SGBM's own disparity at the same points, and a variance that says which points are worse."""
    from twistcap.flow import _lk_kernels as LK
    from twistcap.flow import prepare_frame
    from twistcap.flow.lk import stereo_lk_reference

    rec, truth = open_recording(stereo_recording), SynthTruth(stereo_recording)
    frame = rec.read(2)
    ff = prepare_frame(frame, rec.camera, load_session_config(stereo_recording / "markers.toml").flow.hch,
                       None, rec.stereo_q)
    labels = truth.labels(2)
    forearm = (labels == truth.primitive_names.index("R_forearm") + 1) | (
        labels == truth.primitive_names.index("L_forearm") + 1)
    z = frame.depth
    v, u = np.nonzero(forearm & np.isfinite(z))
    pick = np.random.default_rng(0).choice(len(u), 150, replace=False)
    u, v = u[pick].astype(float), v[pick].astype(float)
    fb = rec.stereo_q[2, 3] / abs(rec.stereo_q[3, 2])
    d_true = fb / truth.depth(2)[v.astype(int), u.astype(int)]
    d_sgbm = fb / z[v.astype(int), u.astype(int)]
    depth = ff.points[..., 2]
    out, ok, var = np.empty(len(u)), np.zeros(len(u), bool), np.empty(len(u))
    LK.stereo_lk(ff.lightness_f32, ff.right_lightness, depth, u, v, d_sgbm, 4, 0.02, 10, out, ok, var)
    ref, ok_ref, var_ref = stereo_lk_reference(ff.lightness_f32, ff.right_lightness, depth, u, v, d_sgbm, 4, 0.02)
    np.testing.assert_array_equal(ok, ok_ref)
    np.testing.assert_allclose(out[ok], ref[ok], atol=1e-5)
    np.testing.assert_allclose(var[ok], var_ref[ok], rtol=1e-3)
    assert ok.mean() > 0.9
    err_lk, err_sgbm = np.abs(out[ok] - d_true[ok]), np.abs(d_sgbm[ok] - d_true[ok])
    # measured: median 0.06 px (1.4 mm at 1.2 m with B = 0.12 m, f = 525 px) against SGBM's 0.12 px
    assert np.median(err_lk) < 0.09
    assert np.median(err_lk) < 0.75 * np.median(err_sgbm)
    # The points the variance calls worse are worse (measured: median error 2.8x that of the better half).
    worse = var[ok] > np.median(var[ok])
    assert np.median(err_lk[worse]) > 1.5 * np.median(err_lk[~worse])


def test_run_through_stereo_uses_the_joint_fit_and_measures_twist(stereo_recording, tmp_path):
    """End to end on the synthetic stereo pair: the stereo defaults (joint fit, frame gap 1) are chosen, and
    they measure the twist better than the RGB-D defaults would on the same stereo depth."""
    from twistcap.evaluation import score_twist
    from twistcap.pipeline import run

    truth = SynthTruth(stereo_recording)
    rmse = {}
    for name, overrides in (("stereo defaults", {}), ("3d fit", {"twist.fit_space": "3d", "twist.frame_gap": 2})):
        config = load_session_config(stereo_recording / "markers.toml", **overrides)
        session = run(open_recording(stereo_recording), config, tmp_path / name).session
        if not overrides:
            assert session["twist_for_sensor"] == {"sensor": "stereo", "fit_space": "joint", "frame_gap": 1,
                                                   "keyframe_max_deg": 15.0, "depth_memory_frames": 4,
                                                   "limb_filter": "off",
                                                   "axis": "markers", "lk_mask": "surface", "lk_fb_average": False}
        scores = score_twist(tmp_path / name, truth)
        assert all(s["estimated_fraction"] > 0.8 for s in scores.values())
        rmse[name] = [s["rate_rmse_deg"] for s in scores.values()]
    # measured on these 8 frames: 0.93 / 1.42 deg/frame with the stereo defaults, 2.1 / 4.2 with the 3D fit
    assert max(rmse["stereo defaults"]) < 1.8 and np.mean(rmse["stereo defaults"]) < 1.4
    assert np.mean(rmse["stereo defaults"]) < 0.6 * np.mean(rmse["3d fit"])
