"""Shared fixtures: synthetic recordings with ground truth, and the real data folder."""

from __future__ import annotations

import multiprocessing
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from twistcap.synth.config import load_synth_config
from twistcap.synth import synthesize
from twistcap.synth.cache import cached_recording

SHARED_DATA = Path(os.environ.get("TWISTCAP_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def shared_data(*parts: str) -> Path:
    """Path into ../shared/data, skipping the test with a reason when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} (../shared/data is not part of a user's clone)")
    return path


_RENDERS: Path | None = None  # pytest's cache folder for rendered scenes (None: caching is off)


@pytest.hookimpl(optionalhook=True)  # a hook of pytest-xdist's: no error where it is absent or disabled
def pytest_xdist_auto_num_workers(config) -> int:
    """``-n auto`` (``make test``): one test worker more than the cores. Some tests spend seconds waiting (on a
    replay's clock, a CLI subprocess, Dask's workers), and a third worker fills that time on two cores."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores + 1


def pytest_configure(config) -> None:
    global _RENDERS
    cache = getattr(config, "cache", None)  # absent with -p no:cacheprovider
    _RENDERS = cache.mkdir("twistcap-renders") if cache is not None else None


def make_recording(root: Path, name: str, *, cached: bool = True, **overrides) -> Path:
    """``root/name``: a synthetic recording of ``load_synth_config(None, **overrides)``.

    Rendered once per configuration and renderer source and kept in pytest's cache (``pytest --cache-clear``
    empties it); each test gets a copy of its own, so a test may damage its files. ``cached=False`` renders
    afresh (the renderer's own tests).
    """
    out = root / name
    if cached and _RENDERS is not None:
        shutil.copytree(cached_recording(_RENDERS, "scene", **overrides), out)
    else:
        synthesize(out, load_synth_config(None, **overrides))
    return out


# Half-size frames (same scene and field of view): markers still to about 1 mm, but the sleeve's texture is too
# coarse for the twist (NaN). For tests of plumbing (live, signals, recording), not of accuracy; 3-4x faster.
HALF_SIZE = {"width": 320, "height": 240, "focal_px": 262.5}


@pytest.fixture(scope="session")
def short_recording(tmp_path_factory) -> Path:
    """12 frames of the default scene (noise on), 640x480."""
    return make_recording(tmp_path_factory.mktemp("synth"), "short", frames=12)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def once_per_session(tmp_path_factory, name: str, build) -> Path:
    """``build(folder)`` run once per test session, not once per test worker: the first worker to ask builds
    ``folder`` under the workers' common temporary root while holding a lock, the others wait and read it.
    (Without xdist the root is this session's own.) Read-only for the tests that use it."""
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder = root / name
    with FileLock(str(root / f"{name}.lock")):
        if not folder.exists():
            scratch = root / f"{name}.building"
            shutil.rmtree(scratch, ignore_errors=True)
            build(scratch)
            scratch.rename(folder)
    return folder


@pytest.fixture(scope="session")
def marker_recording(tmp_path_factory) -> Path:
    """45 frames, R_WRIST hidden in frames 15..24, lighting +-30 %, depth noise 0.0015 z^2 (one copy per session,
    which ``marker_run``'s session.json names)."""
    return once_per_session(tmp_path_factory, "marker_recording", lambda folder: make_recording(
        folder.parent, folder.name, frames=45, hide=[{"marker": "R_WRIST", "start": 15, "stop": 25}]))


@pytest.fixture(scope="session")
def marker_run(marker_recording, tmp_path_factory) -> Path:
    """``twistcap run`` on the marker recording (no report), once per session. Read-only: a test that writes into
    a run's folder takes a copy (``copied_run``)."""
    from twistcap.cli import main

    def build(folder: Path) -> None:
        assert main(["run", str(marker_recording), "--config", str(marker_recording / "markers.toml"), "--out",
                     str(folder / "res"), "--no-report"]) == 0

    return once_per_session(tmp_path_factory, "marker_run", build) / "res"


def copied_run(run_folder: Path, root: Path) -> Path:
    """A copy of a finished run's folder that a test may write into (exports, eval.json, a report)."""
    return Path(shutil.copytree(run_folder, root / run_folder.name))


@pytest.fixture(scope="session")
def crossing_recording(tmp_path_factory) -> Path:
    """Same three colours on both arms; the wrists pass within a marker diameter of each other."""
    return make_recording(tmp_path_factory.mktemp("synth"), "crossing", frames=40, motion="crossing",
                          marker_palette="shared")


def where_it_can_fork(check, *args):
    """``check(*args)`` here when this process may fork (it has no other thread), else in a fresh interpreter:
    a test before it in this worker may have left threads behind (Dask's client does)."""
    from twistcap._fork import can_fork

    if can_fork():
        return check(*args)
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(check, *args).result()


@pytest.fixture(autouse=True)
def no_process_left_behind(request):
    """A test that leaves a child process running (a decoder or link process never closed) fails itself, rather
    than a later test in the same worker that counts the processes it started."""
    before = set(multiprocessing.active_children())
    yield
    left = [p for p in multiprocessing.active_children() if p not in before]
    for proc in left:
        proc.join(timeout=5)  # one that is on its way out
    left = [p.name for p in left if p.is_alive()]
    assert not left, f"{request.node.nodeid} left processes running: {left}"
