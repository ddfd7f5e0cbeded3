"""Frames decoded in processes of their own: the same frames as reading them in place, errors raised at the
frame they hit, and no process or shared memory left behind however the reading ends."""

from __future__ import annotations

import contextlib
import multiprocessing
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from twistcap import InputError, load_config, open_recording, run
from twistcap.io.decoder import ProcessDecoder
from twistcap.io.prefetch import DecodedFrames

from .conftest import HALF_SIZE, make_recording, where_it_can_fork

pytestmark = pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="no fork here")


def _started(decoder: ProcessDecoder) -> tuple[list, str]:
    """What the decoder started: its processes and its shared block's name."""
    return list(decoder.procs), decoder.shm.name


def _gone(started: tuple[list, str]) -> bool:
    """Those processes have stopped and that block is unlinked (only its name is looked for: tests in other
    workers make blocks of their own meanwhile)."""
    procs, name = started
    return not any(p.is_alive() for p in procs) and not Path("/dev/shm", name).exists()


def _assert_frames_equal(a, b):
    assert (a.index, a.time_s) == (b.index, b.time_s)
    # read-only, as Recording.read gives them: numba compiles a kernel again for writable arrays, mid-capture
    assert not a.color.flags.writeable and not a.points.flags.writeable
    np.testing.assert_array_equal(a.color, b.color)
    np.testing.assert_array_equal(a.points, b.points)  # NaN where depth is invalid, in the same places
    assert (a.right is None) == (b.right is None)
    if a.right is not None:
        np.testing.assert_array_equal(a.right, b.right)


@pytest.fixture(scope="module")
def half_size(tmp_path_factory) -> Path:
    """12 half-size frames (rendered here, from the render cache: a fresh interpreter has none)."""
    return make_recording(tmp_path_factory.mktemp("decoder"), "rec", frames=12, **HALF_SIZE)


@pytest.mark.parametrize("stereo", [False, True])
def test_frames_from_decoder_processes_are_the_recordings_frames(half_size, tmp_path, stereo):
    # (the stereo tests' render: one render of that configuration serves both)
    path = make_recording(tmp_path, "stereo", frames=8, stereo=True) if stereo else half_size
    where_it_can_fork(_check_frames_equal_the_recordings, path)


def _check_frames_equal_the_recordings(path):
    rec = open_recording(path)
    positions = range(1, len(rec))
    decoder = ProcessDecoder(rec, positions, workers=2)
    started = _started(decoder)
    frames = list(decoder)
    assert len(frames) == len(positions)
    for position, frame in zip(positions, frames):
        _assert_frames_equal(frame, rec.read(position))
    assert _gone(started)


# a damaged frame within the decoder's first slots, read after a wait: the decoder has sent the frames before
# it and the error, and has exited, before the consumer hands back its first slot
@pytest.mark.parametrize("damaged, wait_s", [(5, 0.0), (2, 1.0)])
def test_a_damaged_frame_is_raised_at_that_frame_and_leaves_nothing_behind(half_size, tmp_path, damaged, wait_s):
    path = shutil.copytree(half_size, tmp_path / "rec")
    (path / "color" / f"{damaged:06d}.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 20)
    where_it_can_fork(_check_a_damaged_frame, path, damaged, wait_s)


def _check_a_damaged_frame(path, damaged, wait_s):
    rec = open_recording(path)
    decoder = ProcessDecoder(rec, range(len(rec)))
    started = _started(decoder)
    time.sleep(wait_s)
    seen = []
    with pytest.raises(InputError, match=f"color/{damaged:06d}.png"):
        for frame in decoder:
            seen.append(frame.index)
    assert seen == list(range(damaged))
    assert _gone(started)


def test_a_reading_stopped_early_or_a_decoder_that_dies_leaves_nothing_behind(half_size):
    where_it_can_fork(_check_stopped_early_and_killed, half_size)


def _check_stopped_early_and_killed(path):
    rec = open_recording(path)
    stopped = ProcessDecoder(rec, range(len(rec)))
    started = _started(stopped)
    frames = iter(stopped)
    assert next(frames).index == 0  # the decoder is ahead by its slots, blocked on the next free one
    frames.close()
    assert _gone(started)
    killed = ProcessDecoder(rec, range(len(rec)))
    started = _started(killed)
    frames = iter(killed)
    next(frames)
    killed.procs[0].kill()  # as the kernel's out-of-memory killer would
    with pytest.raises(InputError, match=r"the decoder process stopped at frame position \d+ \(exit code -9\)"):
        list(frames)
    assert _gone(started)


def test_run_gives_the_same_files_whether_frames_are_decoded_in_processes_or_a_thread(half_size, tmp_path):
    where_it_can_fork(_check_run_either_way, half_size, tmp_path)


def _check_run_either_way(path, out):
    from twistcap.io import prefetch

    minimum, prefetch.MIN_FRAMES_FOR_PROCESSES = prefetch.MIN_FRAMES_FOR_PROCESSES, 0  # restored below
    try:
        rec, config = open_recording(path), load_config(path / "markers.toml")
        with contextlib.closing(DecodedFrames(rec)) as decoded:  # its decoder process forked: stopped here
            assert decoded.processes
        in_processes = run(rec, config, out / "processes").session
        stop = threading.Event()
        other = threading.Thread(target=stop.wait)  # with a second thread running, nothing is forked
        other.start()
        try:
            assert not DecodedFrames(rec).processes
            in_thread = run(rec, config, out / "thread").session
        finally:
            stop.set()
            other.join()
    finally:
        prefetch.MIN_FRAMES_FOR_PROCESSES = minimum
    assert (in_processes["timing"]["decoded_in"], in_thread["timing"]["decoded_in"]) == ("1 process", "1 thread")
    for name in ("markers.csv", "twist.csv", "palm.csv"):
        assert (out / "processes" / name).read_bytes() == (out / "thread" / name).read_bytes(), name


def test_a_decoder_dropped_without_being_closed_stops_its_processes(half_size):
    where_it_can_fork(_check_dropped_decoder, half_size)


def _check_dropped_decoder(path):
    import gc

    decoder = ProcessDecoder(open_recording(path), range(4))
    proc, block = decoder.procs[0], decoder.shm.name
    assert proc.is_alive()
    del decoder
    gc.collect()
    assert not proc.is_alive() and not Path("/dev/shm", block).exists()


def _report_opencv_threads(conn) -> None:
    import cv2

    conn.send(cv2.getNumThreads())


def test_a_worker_is_forked_with_opencvs_thread_pool_stopped():
    """OpenCV's pthreads pool does not survive a fork: a child forked while it had threads could hang in its first
    cv2.remap (a stereo decoder did, once, in CI). Workers start with the pool stopped, so they run OpenCV on
    their own thread, and the parent's pool is as it was."""
    import cv2

    from twistcap._fork import start

    before = cv2.getNumThreads()
    assert before > 1 or multiprocessing.cpu_count() == 1  # the premise: a pool to stop
    ours, theirs = multiprocessing.Pipe()
    proc = multiprocessing.get_context("fork").Process(target=_report_opencv_threads, args=(theirs,))
    start(proc)
    try:
        assert ours.recv() == 1
    finally:
        proc.join(10)
    assert cv2.getNumThreads() == before
