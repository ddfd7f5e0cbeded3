"""The command line: help with examples, version, one-line errors with exit code 2, no partial output."""

import json
import subprocess
import sys

import numpy as np
import pytest

from twistcap import __version__
from twistcap.cli import build_parser, main
from twistcap.io.results import read_markers_csv


def _commands():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sorted(sub.choices)


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"twistcap {__version__}"


@pytest.mark.parametrize("command", _commands())
def test_every_command_has_help_with_an_example(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "example:" in out and f"twistcap {command}" in out.split("example:")[1]


def test_console_script_runs():
    result = subprocess.run([sys.executable, "-m", "twistcap.cli", "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "info" in result.stdout


def test_info_on_synthetic_recording(short_recording, capsys):
    assert main(["info", str(short_recording)]) == 0
    out = capsys.readouterr().out
    assert "frames           12" in out and "640 x 480" in out and "invalid depth" in out


def _error_line(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_info_on_missing_folder(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing")]) == 2
    assert "recording not found" in _error_line(capsys)


def test_info_on_broken_camera_json(short_recording, tmp_path, capsys):
    import shutil

    copy = tmp_path / "rec"
    shutil.copytree(short_recording, copy)
    (copy / "camera.json").write_text("{")
    assert main(["info", str(copy)]) == 2
    line = _error_line(capsys)
    assert "camera.json" in line and "malformed JSON" in line


def test_synth_refuses_existing_folder_and_leaves_it(tmp_path, capsys):
    out = tmp_path / "rec"
    out.mkdir()
    (out / "mine.txt").write_text("data")
    assert main(["synth", str(out), "--frames", "2"]) == 2
    assert "not empty" in _error_line(capsys)
    assert [p.name for p in out.iterdir()] == ["mine.txt"]


def test_synth_bad_hide_flag(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "r"), "--hide", "R_WRIST-3-4"]) == 2
    assert "NAME:START:STOP" in _error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_synth_bad_noise_correlation(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "r"), "--frames", "2", "--noise-correlation", "-2"]) == 2
    assert "sensor.depth_noise_correlation_px" in _error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_gap_warning_is_one_line(short_recording, tmp_path, capsys):
    import shutil

    copy = tmp_path / "rec"
    shutil.copytree(short_recording, copy)
    for sub in ("color", "depth"):
        (copy / sub / "000005.png").unlink()
    assert main(["info", str(copy), "--sample", "2"]) == 0
    err = capsys.readouterr().err
    assert err.startswith("twistcap: warning:") and "jump from 4 to 6" in err
    assert main(["info", str(copy), "--strict"]) == 2


def test_run_on_corrupt_frame_leaves_no_output(short_recording, tmp_path, capsys):
    import shutil

    copy = tmp_path / "rec"
    shutil.copytree(short_recording, copy)
    bad = copy / "depth" / "000007.png"
    bad.write_bytes(bad.read_bytes()[:100])
    out = tmp_path / "res"
    assert main(["run", str(copy), "--config", str(copy / "markers.toml"), "--out", str(out)]) == 2
    line = _error_line(capsys)
    assert "depth/000007.png" in line and "truncated" in line
    assert not any(out.glob("*.csv")) and not (out / "session.json").exists()
    assert main(["track", str(copy), "--config", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2
    assert "missing.toml: config file not found" in _error_line(capsys)


@pytest.mark.slow
def test_batch_runs_each_and_reports_failures(short_recording, tmp_path, capsys):
    out = tmp_path / "out"
    missing = tmp_path / "missing_rec"
    code = main(["batch", str(short_recording), str(missing), "--config", str(short_recording / "markers.toml"),
                 "--out", str(out), "--in-process"])  # the Dask paths: tests/test_batch.py
    assert code == 2
    text = capsys.readouterr()
    assert "missing_rec" in text.out and "failed: " in text.out and "1 of 2 recordings failed" in text.err
    assert (out / short_recording.name / "twist.csv").exists() and not (out / "missing_rec").exists()


def test_pick_colors_proposes_a_config_that_tracks_the_markers(short_recording, tmp_path, capsys):
    from twistcap.config import load_session_config

    toml = tmp_path / "picked.toml"
    assert main(["pick-colors", str(short_recording), "--frame", "3", "--out", str(toml)]) == 0
    config = load_session_config(toml)
    assert len(config.marker) == 6  # the six coloured markers of the scene, nothing else
    out = tmp_path / "tracked"
    assert main(["track", str(short_recording), "--config", str(toml), "--out", str(out)]) == 0
    _, _, names, data = read_markers_csv(out / "markers.csv")
    assert data["tracked"].mean() > 0.95
    # Each proposed marker sits on one of the scene's markers (names are the picker's own).
    from twistcap.synth.truth import SynthTruth

    truth = SynthTruth(short_recording)
    first = data["positions"][0]
    nearest = np.min(np.linalg.norm(first[:, None] - truth.marker_centres[0][None], axis=2), axis=1)
    # The starter config knows no marker size, so a position is the visible cap's, in front of the centre.
    assert np.all(nearest < 0.02)


def test_track_writes_markers_and_a_session_only(short_recording, tmp_path):
    from twistcap.evaluation import evaluate

    out = tmp_path / "tracked"
    assert main(["track", str(short_recording), "--config", str(short_recording / "markers.toml"), "--out",
                 str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["flows.npz", "markers.csv", "session.json"]
    session = json.loads((out / "session.json").read_text())
    assert session["command"] == "track" and session["ended"] == "complete"
    scores = evaluate(out, short_recording)
    assert max(m["rmse_mm"] for m in scores["markers"].values()) < 3.0


@pytest.mark.slow
def test_demo_renders_runs_and_scores_the_example(tmp_path, capsys):
    assert main(["demo", str(tmp_path / "demo"), "--frames", "12"]) == 0
    text = capsys.readouterr().out
    assert "R_FOREARM" in text and "gain" in text
    results = tmp_path / "demo" / "results"
    for name in ("markers.csv", "twist.csv", "palm.csv", "session.json", "eval.json", "report.html"):
        assert (results / name).exists(), name
    scores = json.loads((results / "eval.json").read_text())
    assert all(abs(v["gain"] - 1.0) < 0.2 for v in scores["twist"].values())
