"""Exports (write -> read round trips, units and axes), gap filling, filtering, joint angles, the report."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from twistcap import InputError
from twistcap.cli import main
from twistcap.export import (camera_to_lab, read_bvh, read_c3d, read_csv_wide, read_mot, read_trc, write_c3d,
                             write_csv_wide, write_trc)
from twistcap.io.results import read_markers_csv, read_twist_csv
from twistcap.kinematics import elbow_flexion_deg, fill_gaps, lowpass

from .conftest import copied_run

NAMES = ["A", "B", "C"]
trajectories = arrays(np.float64, (7, 3, 3), elements=st.one_of(st.floats(-2.0, 3.0), st.just(np.nan)))


def _missing_whole_samples(x):
    x = x.copy()
    x[~np.isfinite(x).all(axis=2)] = np.nan
    return x


@settings(max_examples=25, deadline=None)
@given(x=trajectories)
def test_round_trips(x, tmp_path_factory):
    x = _missing_whole_samples(x)
    d = tmp_path_factory.mktemp("rt")
    for write, read, name, atol in ((write_c3d, read_c3d, "m.c3d", 1e-4), (write_trc, read_trc, "m.trc", 1e-6),
                                    (write_csv_wide, read_csv_wide, "m.csv", 1e-6)):
        write(d / name, x, NAMES, 50.0)
        y, names, fps = read(d / name)
        assert names == NAMES and fps == pytest.approx(50.0, rel=1e-4)
        np.testing.assert_allclose(y, x, atol=atol, equal_nan=True)  # NaN in, NaN out


def test_lab_frame_is_y_up_right_handed():
    # a point below the optical axis (camera y down) is below in the lab (Y up); still right-handed
    assert camera_to_lab(np.array([0.1, 0.2, 1.0])).tolist() == [0.1, -0.2, -1.0]
    M = camera_to_lab(np.eye(3))
    assert np.linalg.det(M) == pytest.approx(1.0)


def test_trc_is_millimetres(tmp_path):
    write_trc(tmp_path / "m.trc", np.full((2, 1, 3), 0.5), ["A"], 30.0)
    lines = (tmp_path / "m.trc").read_text().splitlines()
    assert lines[0].startswith("PathFileType\t4") and "mm" in lines[2]
    assert lines[6].split("\t")[2:5] == ["500.0000", "-500.0000", "-500.0000"]


def test_fill_gaps_short_only_and_never_extrapolates():
    t = np.arange(30, dtype=float)
    x = np.stack([t, t ** 2 / 30, np.sin(t / 5)], axis=-1)[:, None, :].repeat(2, axis=1)
    y = x.copy()
    y[5:9, 0] = np.nan  # 4-frame gap: filled
    y[12:25, 1] = np.nan  # 13-frame gap: too long
    y[:2, 0] = np.nan  # leading: never extrapolated
    z = fill_gaps(y, max_gap=5)
    np.testing.assert_allclose(z[5:9, 0], x[5:9, 0], atol=0.02)
    assert np.isnan(z[12:25, 1]).all() and np.isnan(z[:2, 0]).all()
    assert np.isnan(y[5:9, 0]).all()  # input untouched


def test_lowpass_removes_noise_keeps_signal_and_gaps(rng):
    fps = 100.0
    t = np.arange(400) / fps
    signal = np.sin(2 * np.pi * 1.0 * t)
    noisy = signal + 0.05 * rng.standard_normal(len(t))
    noisy[200:210] = np.nan
    out = lowpass(noisy, fps, 6.0)
    ok = np.isfinite(out)
    assert np.isnan(out[200:210]).all()
    assert np.sqrt(np.mean((out[ok] - signal[ok]) ** 2)) < 0.5 * np.sqrt(np.mean((noisy[ok] - signal[ok]) ** 2))
    with pytest.raises(InputError, match="half the frame rate"):
        lowpass(noisy, fps, 60.0)


def test_elbow_flexion():
    s, e = np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.3, 0.0]])
    assert elbow_flexion_deg(s, e, np.array([[0.0, 0.6, 0.0]]))[0] == pytest.approx(0.0)  # straight
    assert elbow_flexion_deg(s, e, np.array([[0.25, 0.3, 0.0]]))[0] == pytest.approx(90.0)
    assert np.isnan(elbow_flexion_deg(s, e, np.array([[np.nan, 0.3, 0.0]])))[0]


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def finished_run(marker_run, tmp_path_factory):
    """The marker recording's run (R_WRIST hidden for 10 frames), exported in every format by the tests."""
    return copied_run(marker_run, tmp_path_factory.mktemp("export"))


@pytest.mark.slow
def test_c3d_export_fills_the_gap(finished_run):
    assert main(["export", str(finished_run), "--format", "c3d", "--fill-gaps", "12", "--lowpass", "6"]) == 0
    x, names, fps = read_c3d(finished_run / "markers.c3d")
    assert fps == 30.0 and "R_WRIST" in names and np.isfinite(x).all()  # the 10-frame gap filled


@pytest.mark.slow
def test_wide_csv_export(finished_run):
    assert main(["export", str(finished_run), "--format", "csv"]) == 0
    header = (finished_run / "markers_wide.csv").read_text().splitlines()[0]
    assert header.startswith("frame,time_s,") and "R_WRIST_x" in header
    assert (finished_run / "markers.csv").read_text().startswith("frame,time_s,marker")


@pytest.mark.slow
def test_report_page_from_the_command_line(finished_run, marker_recording):
    assert main(["report", str(finished_run), "--truth", str(marker_recording)]) == 0
    html = (finished_run / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 4 and "R_FOREARM" in html and "Joint angles" in html
    assert "twistcap-data" in html  # the 3D view's data


def test_export_of_a_folder_without_a_run_is_one_line(tmp_path, capsys):
    assert main(["export", str(tmp_path / "nothing"), "--format", "trc"]) == 2
    assert "markers.csv" in capsys.readouterr().err


@pytest.mark.slow
def test_bvh_export_follows_the_markers_and_the_twist(finished_run):
    out = finished_run
    assert main(["export", str(out), "--format", "bvh", "--fill-gaps", "12"]) == 0
    bvh = read_bvh(out / "skeleton.bvh")
    assert bvh["fps"] == pytest.approx(30.0) and {"R_SHOULDER", "R_ELBOW", "R_WRIST", "L_WRIST"} <= set(bvh["names"])
    _, _, mnames, mdata = read_markers_csv(out / "markers.csv")
    lab = camera_to_lab(mdata["positions"]) * 100.0
    elbow, wrist = mnames.index("R_ELBOW"), mnames.index("R_WRIST")
    seen = np.isfinite(lab[:, [elbow, wrist]]).all(axis=(1, 2))
    fore = bvh["positions"]["R_WRIST"] - bvh["positions"]["R_ELBOW"]
    true_dir = lab[:, wrist] - lab[:, elbow]
    cosine = np.sum(fore * true_dir, axis=1) / np.linalg.norm(fore, axis=1) / np.linalg.norm(true_dir, axis=1)
    assert np.all(cosine[seen] > np.cos(np.radians(0.1)))  # bone directions are the markers'
    assert np.median(np.linalg.norm(bvh["positions"]["R_ELBOW"][seen] - lab[seen, elbow], axis=1)) < 1.0  # cm
    twist = read_twist_csv(out / "twist.csv")["R_FOREARM"]["twist"]
    hand_y = bvh["rotations"]["R_WRIST"][:, :, 1]  # the hand's roll axis, turning about the forearm
    roll = np.degrees(np.arctan2(np.sum(np.cross(hand_y[0], hand_y) * _unit(fore), axis=1), hand_y @ hand_y[0]))
    ok = seen & np.isfinite(twist)
    assert np.max(np.abs((roll - (twist - twist[0]))[ok][:10])) < 3.0  # while the forearm barely swings


@pytest.mark.slow
def test_mot_export_has_elbow_flexion_and_pronation(finished_run):
    out = finished_run
    assert main(["export", str(out), "--format", "mot", "--fill-gaps", "12"]) == 0
    times, cols, degrees = read_mot(out / "angles.mot")
    assert degrees and {"elbow_flex_r", "elbow_flex_l", "pro_sup_r", "pro_sup_l"} <= set(cols)
    twist = read_twist_csv(out / "twist.csv")["R_FOREARM"]["twist"]
    frames = np.rint(times * 30.0).astype(int)
    np.testing.assert_allclose(cols["pro_sup_r"], twist[frames], atol=1e-5)
    _, _, mnames, mdata = read_markers_csv(out / "markers.csv")
    sh, elbow, wrist = (mnames.index(n) for n in ("R_SHOULDER", "R_ELBOW", "R_WRIST"))
    flex = elbow_flexion_deg(mdata["positions"][frames, sh], mdata["positions"][frames, elbow],
                             mdata["positions"][frames, wrist])
    ok = np.isfinite(flex)
    np.testing.assert_allclose(cols["elbow_flex_r"][ok], flex[ok], atol=0.05)  # (gaps filled in the file)
    assert len(times) >= 0.9 * len(twist)


@pytest.mark.slow
def test_mot_lowpass_filters_pronation_like_the_markers(finished_run):
    out = finished_run
    assert main(["export", str(out), "--format", "mot", "--fill-gaps", "12", "--out", str(out / "raw.mot")]) == 0
    assert main(["export", str(out), "--format", "mot", "--fill-gaps", "12", "--lowpass", "3",
                 "--out", str(out / "smooth.mot")]) == 0
    _, cols, _ = read_mot(out / "raw.mot")
    _, smooth, _ = read_mot(out / "smooth.mot")
    raw, low = cols["pro_sup_r"], smooth["pro_sup_r"]
    both = np.isfinite(raw) & np.isfinite(low)
    assert both.sum() > 20 and not np.allclose(raw[both], low[both], atol=1e-3)
    np.testing.assert_allclose(low, lowpass(raw, 30.0, 3.0), atol=1e-4)  # the markers' filter (tested above)
    assert np.std(np.diff(low[both], 2)) < 0.7 * np.std(np.diff(raw[both], 2))
    assert np.median(np.abs(low[both] - raw[both])) < 1.0  # degrees


def _arm_motion(T=60, seed=0):
    """Two arms with constant segment lengths, swinging, and forearm hand frames turned by a known twist."""
    from twistcap.geometry import axis_angle_matrix
    from twistcap.twist.link import link_frame

    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0, T)
    names = ["L_SHOULDER", "L_ELBOW", "L_WRIST", "R_SHOULDER", "R_ELBOW", "R_WRIST"]
    x = np.zeros((T, 6, 3))
    palms = {}
    for k, side in enumerate((1.0, -1.0)):
        sh = np.stack([0.18 * side + 0.02 * np.sin(t), -0.2 + 0.01 * t, 1.3 + 0.03 * np.cos(t)], axis=1)
        up = _unit(np.stack([0.3 * side + 0.2 * np.sin(2 * t + k), np.ones(T), 0.2 * np.cos(t + rng.random())], 1))
        fore = _unit(np.stack([0.2 * side * np.cos(t), 0.6 + 0.3 * np.sin(3 * t), -0.8 + 0.2 * t], axis=1))
        el, wr = sh + 0.28 * up, sh + 0.28 * up + 0.25 * fore
        x[:, 3 * k], x[:, 3 * k + 1], x[:, 3 * k + 2] = sh, el, wr
        angle = np.radians(60.0 * np.sin(2.0 * t + k))
        frames = np.stack([axis_angle_matrix(_unit(wr[i] - el[i]), angle[i]) @ link_frame(el[i], wr[i])
                           for i in range(T)])
        palms[(names[3 * k + 1], names[3 * k + 2])] = frames
    return x, names, palms


def test_bvh_round_trip_positions_and_hand_roll(tmp_path):
    from twistcap.export import link_chains, write_bvh
    from types import SimpleNamespace as L

    x, names, palms = _arm_motion()
    x[7, 4] = np.nan  # a lost elbow: the frame repeats the last complete pose
    links = [L(from_="L_SHOULDER", to="L_ELBOW"), L(from_="L_ELBOW", to="L_WRIST"),
             L(from_="R_SHOULDER", to="R_ELBOW"), L(from_="R_ELBOW", to="R_WRIST")]
    chains = link_chains(links)
    assert chains == [["L_SHOULDER", "L_ELBOW", "L_WRIST"], ["R_SHOULDER", "R_ELBOW", "R_WRIST"]]
    write_bvh(tmp_path / "a.bvh", x, names, 60.0, chains, palms)
    bvh = read_bvh(tmp_path / "a.bvh")
    assert bvh["fps"] == pytest.approx(60.0)
    lab = camera_to_lab(x) * 100.0
    lab[7] = lab[6]
    for k, m in enumerate(names):
        # constant bone lengths here, so forward kinematics lands on the markers (to the file's 4 decimals)
        assert np.max(np.linalg.norm(bvh["positions"][m] - lab[:, k], axis=1)) < 1e-3, m
        if not m.endswith("SHOULDER"):
            parent = names[k - 1]
            bone = bvh["positions"][m] - bvh["positions"][parent]
            true = lab[:, k] - lab[:, k - 1]
            assert np.max(np.degrees(np.arccos(np.clip(np.sum(_unit(bone) * _unit(true), 1), -1, 1)))) < 1e-3
    # the hand's roll axis is the hand frame's y (lab frame): pronation and supination turn it
    for (a, b), frames in palms.items():
        s = -1.0 if a.startswith("L_") else 1.0  # rest pose: first chain along -X
        R0 = np.diag([s, s, 1.0])
        hand = np.einsum("tij,jk->tik", bvh["rotations"][b], R0)
        y_lab = camera_to_lab(frames[:, :, 1])
        ok = np.arange(len(frames)) != 7
        assert np.max(np.linalg.norm(hand[ok, :, 1] - y_lab[ok], axis=1)) < 1e-3


def test_bvh_reads_in_an_independent_parser(tmp_path):
    """The file is standard BVH: the ``bvh`` package (python-bvh) finds the same joints, frames and values."""
    from bvh import Bvh  # a test dependency (pyproject: test extras)
    from twistcap.export import write_bvh

    x, names, palms = _arm_motion(T=12)
    write_bvh(tmp_path / "a.bvh", x, names, 60.0, [names[:3], names[3:]], palms)
    other = Bvh((tmp_path / "a.bvh").read_text())
    assert other.get_joints_names() == ["Root", *names] and other.nframes == 12
    assert other.frame_time == pytest.approx(1 / 60.0)
    assert other.joint_offset("R_ELBOW") == pytest.approx((28.0, 0.0, 0.0), abs=0.01)
    ours = read_bvh(tmp_path / "a.bvh")
    from scipy.spatial.transform import Rotation

    angles = np.array(other.frames_joint_channels(names[4], ["Zrotation", "Xrotation", "Yrotation"]), float)
    parent = ours["rotations"]["R_SHOULDER"]
    local = np.einsum("tji,tjk->tik", parent, ours["rotations"]["R_ELBOW"])
    np.testing.assert_allclose(Rotation.from_euler("ZXY", angles, degrees=True).as_matrix(), local, atol=1e-5)


def test_bvh_bad_input(tmp_path):
    from twistcap.export import write_bvh

    x, names, palms = _arm_motion(T=5)
    with pytest.raises(InputError, match="marker NOPE"):
        write_bvh(tmp_path / "a.bvh", x, names, 30.0, [["NOPE", "L_ELBOW"]])
    with pytest.raises(InputError, match="no frame"):
        write_bvh(tmp_path / "a.bvh", np.full_like(x, np.nan), names, 30.0, [names[:3]])
    assert not (tmp_path / "a.bvh").exists()
    (tmp_path / "bad.bvh").write_text("HIERARCHY\nROOT x\n{\n")
    with pytest.raises(InputError, match="malformed BVH"):
        read_bvh(tmp_path / "bad.bvh")


def test_mot_format_and_bad_input(tmp_path):
    from twistcap.export import write_mot

    t = np.arange(5) / 30.0
    n = write_mot(tmp_path / "a.mot", t, {"pro_sup_r": np.array([0, 1, np.nan, 3, 4.0]), "elbow_flex_r": np.ones(5)})
    assert n == 4  # the row with a missing value is left out, not written as NaN
    text = (tmp_path / "a.mot").read_text()
    assert text.startswith("a\nversion=1\nnRows=4\nnColumns=3\ninDegrees=yes\nendheader\ntime\tpro_sup_r\t")
    times, cols, _ = read_mot(tmp_path / "a.mot")
    np.testing.assert_allclose(times, t[[0, 1, 3, 4]], atol=1e-6)
    np.testing.assert_allclose(cols["pro_sup_r"], [0, 1, 3, 4])
    with pytest.raises(InputError, match="no frame with every angle"):
        write_mot(tmp_path / "b.mot", t, {"x": np.full(5, np.nan)})
    assert not (tmp_path / "b.mot").exists()
    (tmp_path / "c.mot").write_text("nothing here\n")
    with pytest.raises(InputError, match="malformed OpenSim motion file"):
        read_mot(tmp_path / "c.mot")
