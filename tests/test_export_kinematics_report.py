"""Exports (write -> read round trips, units and axes), gap filling, filtering, joint angles, the report."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from twistcap import InputError
from twistcap.cli import main
from twistcap.export import camera_to_lab, read_c3d, read_csv_wide, read_trc, write_c3d, write_csv_wide, write_trc
from twistcap.kinematics import elbow_flexion_deg, fill_gaps, lowpass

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


def test_cli_export_and_report(marker_recording, tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["run", str(marker_recording), "--config", str(marker_recording / "markers.toml"), "--out",
                 str(out)]) == 0
    assert main(["export", str(out), "--format", "c3d", "--fill-gaps", "12", "--lowpass", "6"]) == 0
    x, names, fps = read_c3d(out / "markers.c3d")
    assert fps == 30.0 and "R_WRIST" in names and np.isfinite(x).all()  # the 10-frame gap filled
    assert main(["export", str(out), "--format", "csv"]) == 0
    assert (out / "markers_wide.csv").exists() and (out / "markers.csv").read_text().startswith("frame,time_s,marker")
    assert main(["report", str(out), "--truth", str(marker_recording)]) == 0
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and "R_FOREARM" in html
    assert main(["export", str(tmp_path / "nothing"), "--format", "trc"]) == 2
    assert "markers.csv" in capsys.readouterr().err
