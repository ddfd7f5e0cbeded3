"""Batch: every recording as one Dask task, outputs equal to `run`'s, failures kept in their row, resumable."""

from __future__ import annotations

import csv
import importlib.util
import json
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from twistcap import load_config, open_recording, run
from twistcap.batch import expand_recordings, run_batch
from twistcap.cli import main

from .conftest import make_recording

# Skipped without importing Dask: that takes a second, in every test worker that collects this module.
pytestmark = [pytest.mark.slow, pytest.mark.skipif(importlib.util.find_spec("distributed") is None,
                                                    reason="Dask is the optional extra twistcap[batch]")]

OUTPUTS = ("markers.csv", "twist.csv", "palm.csv")


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """Three small synth recordings (6 frames, different seeds) and one whose camera.json is damaged."""
    root = tmp_path_factory.mktemp("study")
    for i in range(3):
        make_recording(root, f"s{i}", frames=6, seed=i)
    broken = shutil.copytree(root / "s0", root / "s3_broken")
    (broken / "camera.json").write_text("{ not json", encoding="utf-8")
    return root


def rows(path: Path) -> dict[str, dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return {r["recording"]: r for r in csv.DictReader(f)}


def test_batch_on_a_local_cluster_equals_run_and_keeps_a_failure_in_its_row(study, tmp_path):
    config = load_config(study / "s0" / "markers.toml")
    recordings = sorted(study.iterdir())
    report = run_batch(recordings, config, tmp_path / "out", workers=1)

    assert report.count("done") == 3 and len(report.failed) == 1
    table = rows(tmp_path / "out" / "batch.csv")
    assert table["s3_broken"]["status"] == "failed"
    assert "camera.json" in table["s3_broken"]["error"]
    assert {table[f"s{i}"]["frames"] for i in range(3)} == {"6"}
    assert float(table["s0"]["R_FOREARM.gain"]) == pytest.approx(1.0, abs=0.15)  # eval.json where there is truth
    workers = {o.worker for o in report.outcomes if o.status == "done"}
    assert len(workers) >= 1 and all(":" in w for w in workers)
    for i in range(3):
        direct = tmp_path / f"direct{i}"
        run(open_recording(study / f"s{i}"), config, direct)
        for name in OUTPUTS:
            assert (tmp_path / "out" / f"s{i}" / name).read_bytes() == (direct / name).read_bytes(), (i, name)
    assert not list((tmp_path / "out").rglob("*.tmp"))


def test_a_batch_started_again_runs_only_what_is_missing_failed_or_changed(study, tmp_path):
    config = load_config(study / "s0" / "markers.toml")
    out = tmp_path / "out"
    first = run_batch([study / "s0", study / "s1"], config, out, in_process=True)
    assert [o.status for o in first.outcomes] == ["done", "done"]
    stamp = (out / "s0" / "session.json").stat().st_mtime_ns

    second = run_batch(sorted(study.iterdir()), config, out, in_process=True)  # what is skipped: not Dask's job
    assert [o.status for o in second.outcomes] == ["skipped", "skipped", "done", "failed"]
    assert (out / "s0" / "session.json").stat().st_mtime_ns == stamp
    assert rows(out / "batch.csv")["s0"]["status"] == "skipped"

    changed = load_config(study / "s0" / "markers.toml", **{"twist.min_flows": 9})
    third = run_batch([study / "s0", study / "s1"], changed, out, in_process=True)
    assert [o.status for o in third.outcomes] == ["done", "done"]
    forced = run_batch([study / "s0"], changed, out, in_process=True, force=True)
    assert forced.outcomes[0].status == "done"


def test_batch_against_a_scheduler_and_workers_started_as_processes(study, tmp_path, monkeypatch):
    import threading

    import tqdm

    monkeypatch.setattr(tqdm.tqdm, "monitor_interval", 10)  # tqdm's default, whatever ran before in this process
    bin_dir = Path(sys.executable).parent
    scheduler_file = tmp_path / "scheduler.json"
    scheduler = subprocess.Popen([str(bin_dir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                  "--no-dashboard", "--scheduler-file", str(scheduler_file)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())["address"]
        worker = subprocess.Popen([str(bin_dir / "dask"), "worker", address, "--nthreads", "1", "--no-nanny",
                                   "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        code = main(["batch", str(study / "s1"), str(study / "s2"), "--config", str(study / "s0" / "markers.toml"),
                     "--out", str(tmp_path / "out"), "--scheduler", address])
        assert code == 0
        assert [r["status"] for r in rows(tmp_path / "out" / "batch.csv").values()] == ["done", "done"]
        # no progress-bar monitor thread left behind: a process with one thread more forks no decoders
        assert "tqdm_monitor" not in [t.name for t in threading.enumerate()]
    finally:
        for p in (worker, scheduler):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    # Dask's own shutdown, after the batch's results were checked: once on a cold CI machine (every
                    # kernel compiling at once) the worker took longer than 30 s to close. Not this test's subject.
                    p.kill()
                    p.wait(timeout=30)
                    warnings.warn(f"{p.args[1]} did not stop within 30 s of SIGTERM; killed")


def test_recordings_from_a_glob_or_a_list_file(study, tmp_path):
    listing = tmp_path / "list.txt"
    listing.write_text(f"# the study\n{study / 's1'}\n{study / 's0'}\n", encoding="utf-8")
    assert expand_recordings([f"@{listing}"]) == [study / "s1", study / "s0"]
    assert [p.name for p in expand_recordings([str(study / "s[01]")])] == ["s0", "s1"]


@pytest.mark.parametrize("argv, message", [
    (["--scheduler", "tcp://127.0.0.1:1", "--connect-timeout", "0.5"], "cannot connect"),
    (["--workers", "0"], "workers: must be at least 1"),
    (["--scheduler", "tcp://127.0.0.1:1", "--connect-timeout", "0"], "connect timeout: must be positive"),
])
def test_bad_batch_input_is_one_line_and_exit_2(study, tmp_path, capsys, argv, message):
    code = main(["batch", str(study / "s0"), "--config", str(study / "s0" / "markers.toml"),
                 "--out", str(tmp_path / "out"), "--force", *argv])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and err[-1].startswith("twistcap: error:")
