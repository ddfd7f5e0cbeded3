"""Live capture without a camera: a recording replayed on a clock, video files for OpenCV cameras, a
pyrealsense2 software_device for a RealSense; stopping by signal; bad sources."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from twistcap import InputError, load_config, open_recording, run
from twistcap._stop import stop_on_signals
from twistcap.cli import main
from twistcap.evaluation import evaluate
from twistcap.live import LatestSlot, ReplaySource, capture
from twistcap.live.slot import Captured
from twistcap.io.results import read_markers_csv

from .conftest import HALF_SIZE, make_recording

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def replay_recording(tmp_path_factory) -> Path:
    """40 frames of the default two-arm scene, half size."""
    return make_recording(tmp_path_factory.mktemp("live"), "rec", frames=40, **HALF_SIZE)


@pytest.fixture(scope="module")
def long_recording(tmp_path_factory) -> Path:
    """180 half-size frames (6 s): long enough to be stopped half-way."""
    return make_recording(tmp_path_factory.mktemp("live"), "long", frames=180, **HALF_SIZE)


def test_the_slot_keeps_the_newest_frame_and_counts_the_ones_it_replaced():
    slot = LatestSlot()
    for k in range(3):
        slot.put(Captured(k, 0.0))  # any payload does for the mailbox
    assert slot.get(timeout=0.1).frame == 2
    assert (slot.delivered, slot.dropped) == (3, 2)
    assert slot.get(timeout=0.05) is None
    slot.close()
    assert slot.closed and slot.get() is None


def test_a_slow_pipeline_drops_frames_and_keeps_the_cameras_frame_numbers(replay_recording, tmp_path):
    config = load_config(replay_recording / "markers.toml")
    result = capture(ReplaySource(open_recording(replay_recording)), config, tmp_path / "out",
                     on_result=lambda r: time.sleep(0.08))  # ~3 frame periods per frame on purpose
    live = result.session["live"]
    assert live["frames_captured"] == 40 and live["ended"] == "end of source"
    assert live["frames_dropped"] >= 15
    assert live["frames_processed"] + live["frames_dropped"] == 40
    frames, times, names, data = read_markers_csv(tmp_path / "out" / "markers.csv")
    assert len(frames) == live["frames_processed"]
    assert np.all(np.diff(frames) >= 1) and np.any(np.diff(frames) > 1)  # gaps where frames were dropped
    np.testing.assert_allclose(times, frames / 30.0, atol=1e-6)  # the camera's own times
    scores = evaluate(tmp_path / "out", replay_recording)
    # Markers close to offline despite the jumps across dropped frames: offline, with the two-way smoother,
    # ~1 mm; here the causal filter only, with two of every three frames dropped: 1.5-2.5 mm.
    assert max(m["rmse_mm"] for m in scores["markers"].values()) < 4.0
    assert min(m["detection_rate"] for m in scores["markers"].values()) == 1.0
    assert not list((tmp_path / "out").glob("*.tmp"))


def test_replay_keeps_up_when_the_pipeline_does_and_records_what_it_captured(replay_recording, tmp_path):
    config = load_config(replay_recording / "markers.toml")
    # Every kernel this scene's frames reach loaded first (a fresh clone's first call of a kernel that the live
    # warm-up did not reach compiles it, mid-capture).
    run(open_recording(replay_recording), config)
    # A quarter of real time on half-size frames: room to spare even when other tests load both cores (at half
    # real time, four test workers on two cores made it drop frames).
    result = capture(ReplaySource(open_recording(replay_recording), speed=0.25), config, tmp_path / "out",
                     record=tmp_path / "copy")
    live = result.session["live"]
    frames, *_ = read_markers_csv(tmp_path / "out" / "markers.csv")
    assert live["frames_dropped"] <= 4, f"dropped: {sorted(set(range(40)) - set(frames.tolist()))}"
    assert live["latency_ms"]["median"] < 400  # one frame's processing; a queue would reach seconds
    assert live["recording"]["frames"] == 40
    copy = open_recording(tmp_path / "copy")
    original = open_recording(replay_recording)
    assert len(copy) == 40
    np.testing.assert_array_equal(copy.read(7).color, original.read(7).color)
    np.testing.assert_allclose(copy.read(7).points, original.read(7).points, atol=1e-3, equal_nan=True)


def _delivered(source: ReplaySource) -> list:
    """Every frame ``source`` delivers (through its tap), to its end."""
    frames, slot = [], LatestSlot()
    source.start(slot, tap=lambda item: frames.append(item.frame))
    source._thread.join(timeout=60)
    assert slot.closed and source.error is None
    return frames


def test_a_preloaded_replay_delivers_the_frames_a_streamed_one_does(replay_recording, monkeypatch):
    from twistcap.live import sources

    preloaded = ReplaySource(open_recording(replay_recording), speed=8.0)
    assert preloaded.preload and preloaded.describe()["preloaded"]  # RGB-D within the budget: the default
    streamed = ReplaySource(open_recording(replay_recording), speed=8.0, preload=False)
    a, b = _delivered(preloaded), _delivered(streamed)
    assert [f.index for f in a] == [f.index for f in b] == list(range(40))
    assert [f.time_s for f in a] == [f.time_s for f in b]
    np.testing.assert_array_equal(a[25].color, b[25].color)
    np.testing.assert_array_equal(a[25].points, b[25].points)
    monkeypatch.setattr(sources, "PRELOAD_MAX_BYTES", 39 * sources._frame_bytes(preloaded.camera))
    assert not ReplaySource(open_recording(replay_recording)).preload  # 40 frames do not fit: decoded as they play


def test_a_stop_while_a_replay_preloads_delivers_nothing_and_ends(long_recording):
    source = ReplaySource(open_recording(long_recording))
    slot = LatestSlot()
    source.start(slot)
    source.stop()  # within the first of its 180 frames' decoding
    assert not source._thread.is_alive() and slot.closed
    assert source.captured == 0 and not source.started.is_set()


def test_a_damaged_frame_in_a_preloaded_replay_ends_the_capture_in_one_line(replay_recording, tmp_path):
    import multiprocessing
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(replay_recording, rec)
    damaged = sorted((rec / "color").glob("*.png"))[10]
    damaged.write_bytes(damaged.read_bytes()[:200])  # truncated
    with pytest.raises(InputError, match=f"{damaged.name}: colour image is truncated"):
        capture(ReplaySource(open_recording(rec)), load_config(rec / "markers.toml"), tmp_path / "out")
    live = json.loads((tmp_path / "out" / "session.json").read_text())["live"]  # saved before the error
    assert live["ended"].startswith("source failed")
    assert live["frames_captured"] == 0  # the preload met it before the clock started
    assert not multiprocessing.active_children()  # the decoder process has ended


def test_a_duration_counts_from_the_first_frame_not_from_the_preload(replay_recording, tmp_path):
    config = load_config(replay_recording / "markers.toml")
    result = capture(ReplaySource(open_recording(replay_recording)), config, tmp_path / "out", duration_s=0.5)
    live = result.session["live"]
    assert live["ended"] == "duration" and live["source"]["preloaded"]
    assert 8 <= live["frames_captured"] <= 22  # 0.5 s at 30 frames/s: 15


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _wait_for_rows(out: Path, proc: subprocess.Popen, timeout: float = 60.0, *, written: bool = False) -> None:
    """Until the run is under way (its temporary row files exist; ``written``: with a frame's rows in them, as
    live flushes each frame's, after a replay's preload), and then half a second more."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(proc.stderr.read())
        files = list(out.glob("twist.csv.*.tmp")) if out.exists() else []
        if files and (not written or len(files[0].read_text().splitlines()) > 1):
            time.sleep(0.5)
            return
        time.sleep(0.05)
    raise AssertionError("no rows appeared")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_either_signal_sets_the_stop_flag_and_a_second_ctrl_c_interrupts(signum):
    """The one handler that every command's stop goes through (so the commands below need one signal each)."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers are installed from the main thread only")
    before = signal.getsignal(signum)
    with stop_on_signals() as stop:
        assert not stop.is_set()
        os.kill(os.getpid(), signum)
        assert stop.wait(5.0)
        if signum == signal.SIGINT:
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signum)
                time.sleep(5.0)  # the handler raises in this thread at its next bytecode
        else:
            os.kill(os.getpid(), signum)  # a second SIGTERM: still only the flag
    assert signal.getsignal(signum) is before


@pytest.mark.parametrize(("command", "signum"), [("live", signal.SIGINT), ("run", signal.SIGTERM)])
def test_a_signal_mid_capture_keeps_every_processed_frame(long_recording, tmp_path, command, signum):
    out = tmp_path / "out"
    source = [f"replay:{long_recording}", "--speed", "0.5"] if command == "live" else [str(long_recording)]
    proc = subprocess.Popen([sys.executable, "-m", "twistcap.cli", command, *source, "--config",
                             str(long_recording / "markers.toml"), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_rows(out, proc, written=command == "live")
    proc.send_signal(signum)
    code = proc.wait(timeout=60)
    assert code == 0, proc.stderr.read()
    session = json.loads((out / "session.json").read_text())
    assert session["ended"] == "stopped"
    processed = session["frames_processed"]
    assert 0 < processed < 180
    for name in ("markers.csv", "twist.csv", "palm.csv"):
        rows = _rows(out / name)
        assert len({r["frame"] for r in rows}) == processed, name
    if command == "live":
        assert session["live"]["frames_processed"] == processed
    assert not list(out.glob("*.tmp"))


def _video(path: Path, images: list[np.ndarray], fps: float) -> Path:
    h, w = images[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h))  # lossless
    assert writer.isOpened()
    for image in images:
        writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


@pytest.fixture(scope="module")
def stereo_videos(tmp_path_factory):
    """A synthetic stereo recording as two video files, and as one side-by-side video."""
    from twistcap.io.images import read_color

    root = tmp_path_factory.mktemp("videos")
    rec = make_recording(root, "stereo", frames=12, stereo=True)  # full size: half-size stereo reads depth 2x coarser
    lefts = [read_color(p) for p in sorted((rec / "left").glob("*.png"))]
    rights = [read_color(p) for p in sorted((rec / "right").glob("*.png"))]
    return {"recording": rec, "left": _video(root / "left.avi", lefts, 30.0),
            "right": _video(root / "right.avi", rights, 30.0),
            "sbs": _video(root / "sbs.avi", [np.hstack(p) for p in zip(lefts, rights)], 30.0)}


@pytest.mark.parametrize("layout", ["two cameras", "side by side"])
def test_opencv_stereo_cameras_from_video_files(stereo_videos, tmp_path, layout):
    rec = stereo_videos["recording"]
    devices = f"opencv:{stereo_videos['left']},{stereo_videos['right']}" if layout == "two cameras" else \
        f"opencv:{stereo_videos['sbs']}"
    argv = ["live", devices, "--config", str(rec / "markers.toml"), "--out", str(tmp_path / "out"),
            "--stereo-calib", str(rec / "stereo.yaml"), "--record", str(tmp_path / "copy")]
    assert main(argv + (["--side-by-side"] if layout == "side by side" else [])) == 0
    session = json.loads((tmp_path / "out" / "session.json").read_text())
    assert session["live"]["frames_captured"] == 12
    frames, _, names, data = read_markers_csv(tmp_path / "out" / "markers.csv")
    assert data["tracked"].mean() > 0.9
    scores = evaluate(tmp_path / "out", rec)
    assert max(m["rmse_mm"] for m in scores["markers"].values()) < 5.0  # offline: 0.5-1.6 mm
    copy = open_recording(tmp_path / "copy")  # the stereo layout, which run reads again
    assert len(copy) == 12 and copy.stereo_q is not None


@pytest.mark.parametrize("preload", [True, False])
def test_a_stereo_replay_matches_only_the_pairs_it_processes(stereo_videos, tmp_path, preload):
    rec = stereo_videos["recording"]
    config = load_config(rec / "markers.toml")
    source = ReplaySource(open_recording(rec, stereo=config.stereo), preload=None if preload else False)
    assert source.preload == preload  # by default its raw views in memory, as a stereo camera hands them over
    result = capture(source, config, tmp_path / "out", on_result=lambda r: time.sleep(0.1))
    live = result.session["live"]
    assert live["frames_captured"] == 12 and live["frames_dropped"] >= 4  # ~4 frame periods per frame
    # A pair is matched when the pipeline is ready for it, never to be dropped (one may be matched as the
    # capture ends).
    assert live["frames_processed"] <= live["stereo_pairs_matched"] <= live["frames_processed"] + 1
    frames, times, *_ = read_markers_csv(tmp_path / "out" / "markers.csv")
    np.testing.assert_allclose(times, frames / 30.0, atol=1e-6)  # the camera's numbers and times
    scores = evaluate(tmp_path / "out", rec)
    assert max(m["rmse_mm"] for m in scores["markers"].values()) < 5.0


def test_a_calibration_for_another_size_is_one_line_and_exit_2(stereo_videos, tmp_path, capsys):
    rec = stereo_videos["recording"]
    sbs = stereo_videos["sbs"]  # twice as wide as the calibration: read as two cameras, not side by side
    code = main(["live", f"opencv:{sbs},{sbs}", "--config", str(rec / "markers.toml"), "--out",
                 str(tmp_path / "out"), "--stereo-calib", str(rec / "stereo.yaml")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "the stereo calibration is for" in err[-1]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("source, message", [
    ("replay:/nonexistent/rec", "recording not found"),
    ("webcam:0", "unknown source"),
    ("opencv:0,1", "needs its calibration"),
])
def test_bad_sources_are_one_line_and_exit_2(replay_recording, tmp_path, capsys, source, message):
    code = main(["live", source, "--config", str(replay_recording / "markers.toml"), "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and err[-1].startswith("twistcap: error:")


WARMED_UP_CAPTURE = """
import sys
from pathlib import Path
import numba
from twistcap import load_config, open_recording
from twistcap._warmup import warm_up
from twistcap.live import ReplaySource, capture

def compiled():
    import importlib
    from twistcap._warmup import KERNEL_MODULES
    modules = [importlib.import_module("twistcap." + m.removesuffix(".py").replace("/", ".")) for m in KERNEL_MODULES]
    return {(m.__name__, n, str(sig)) for m in modules for n, f in vars(m).items()
            if hasattr(f, "signatures") for sig in f.signatures}

rec = Path(sys.argv[1])
warm_up()
before = compiled()
modules = set(sys.modules)
capture(ReplaySource(open_recording(rec), speed=8.0), load_config(rec / "markers.toml"), sys.argv[2])
# (multiprocessing's: the decoder process starts with the source, before its first frame)
print(sorted(m for m in set(sys.modules) - modules if not m.startswith(("twistcap", "multiprocessing"))))
print(sorted(compiled() - before))
"""


def test_after_the_warm_up_a_capture_compiles_no_kernel(replay_recording, tmp_path):
    """Each kernel variant a capture reaches is loaded by the warm-up: one compiled mid-capture (a frame array
    handed over writable instead of read-only, a one-row column contiguous instead of strided) cost a fresh
    install's first capture half a second, and its frames."""
    out = subprocess.run([sys.executable, "-c", WARMED_UP_CAPTURE, str(replay_recording), str(tmp_path / "out")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    *_, imported, kernels = out.stdout.strip().splitlines()
    assert kernels == "[]"
    # nor a library imported while frames arrive (scipy.spatial for palm.csv's quaternions: 60-110 ms)
    assert imported == "[]", imported


def test_the_warm_up_renders_its_example_once_into_the_users_cache(tmp_path, monkeypatch):
    from twistcap import _warmup

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(_warmup, "_done", set())
    assert _warmup.warm_up() > 0
    (example,) = (tmp_path / "twistcap" / "warmup").iterdir()
    stamp = (example / "color" / "000000.png").stat().st_mtime_ns
    assert _warmup.warm_up() == 0.0  # once per process
    _warmup._done.clear()  # a new process: the example is read from the cache, not rendered again
    _warmup.warm_up()
    assert list((tmp_path / "twistcap" / "warmup").iterdir()) == [example]
    assert (example / "color" / "000000.png").stat().st_mtime_ns == stamp
