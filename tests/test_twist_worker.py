"""Twist links in a process of their own: the same estimates as in the pipeline's process, an error raised at
the frame it hit, and no process or shared memory left behind however the pipeline ends."""

from __future__ import annotations

import math
import multiprocessing
from pathlib import Path

import pytest

from twistcap import InputError, load_config, open_recording, run
from twistcap.pipeline import Pipeline
from twistcap.twist import LinkTwist

from .conftest import where_it_can_fork

pytestmark = pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="no fork here")


def _gone(link_process) -> bool:
    return not link_process.proc.is_alive() and not Path("/dev/shm", link_process.shm_name).exists()


def test_a_link_reads_the_same_in_a_process_of_its_own(short_recording):
    where_it_can_fork(_check_same_estimates, short_recording)


def _check_same_estimates(path):
    rec, config = open_recording(path), load_config(path / "markers.toml")
    frames = [rec.read(i) for i in range(len(rec))]
    estimates = {}
    for in_process in (False, True):
        with Pipeline(config, rec.camera, fps=rec.fps, link_process=in_process) as pipeline:
            assert pipeline.links_in_own_process == (1 if in_process else 0)
            worker = pipeline.link_process
            estimates[in_process] = [result.twist for result in map(pipeline.step, frames)]
        if in_process:
            assert _gone(worker)
    names = [link.name for link in config.twist_links]
    rates = 0
    for here, there in zip(estimates[False], estimates[True]):
        assert [e.link for e in here] == [e.link for e in there] == names  # in the configuration's order
        for a, b in zip(here, there):
            assert (a.n_flows, a.direction) == (b.n_flows, b.direction)
            assert a.twist_deg == b.twist_deg and (a.rate_deg == b.rate_deg or math.isnan(a.rate_deg + b.rate_deg))
            rates += math.isfinite(a.rate_deg) and a.n_flows > 0
    assert rates >= len(names) * (len(frames) - 2)  # the links did measure
    assert run(rec, config).session["timing"]["links_in_own_process"] == 0  # too short to pay for the process
    from twistcap.io import prefetch

    minimum, prefetch.MIN_FRAMES_FOR_PROCESSES = prefetch.MIN_FRAMES_FOR_PROCESSES, 0
    try:
        assert run(rec, config).session["timing"]["links_in_own_process"] == 1
    finally:
        prefetch.MIN_FRAMES_FOR_PROCESSES = minimum


def test_an_error_in_the_link_process_is_raised_at_its_frame_and_the_process_stops(short_recording):
    where_it_can_fork(_check_error_at_frame, short_recording)


def _check_error_at_frame(path):
    rec, config = open_recording(path), load_config(path / "markers.toml")
    failing_link = config.twist_links[1].name  # updated in the link process
    update = LinkTwist.update

    def fails_at_frame_3(self, ff, observations):
        if self.link.name == failing_link and ff.index == 3:
            raise InputError(f"{failing_link}: cannot measure frame 3")
        return update(self, ff, observations)

    LinkTwist.update = fails_at_frame_3  # before the fork: the link process has it too
    try:
        pipeline = Pipeline(config, rec.camera, fps=rec.fps, link_process=True)
        worker = pipeline.link_process
        for i in range(3):
            pipeline.step(rec.read(i))
        with pytest.raises(InputError, match=f"{failing_link}: cannot measure frame 3"):
            pipeline.step(rec.read(3))
        pipeline.close()
    finally:
        LinkTwist.update = update
    assert _gone(worker)


def test_a_killed_link_process_is_reported_not_waited_for(short_recording):
    where_it_can_fork(_check_killed, short_recording)


def _check_killed(path):
    rec, config = open_recording(path), load_config(path / "markers.toml")
    with Pipeline(config, rec.camera, fps=rec.fps, link_process=True) as pipeline:
        worker = pipeline.link_process
        pipeline.step(rec.read(0))
        worker.proc.kill()  # as the kernel's out-of-memory killer would
        with pytest.raises(RuntimeError, match=r"the twist link process stopped \(exit code -9\)"):
            pipeline.step(rec.read(1))
    assert _gone(worker)


def test_without_shared_memory_the_links_stay_in_the_pipelines_process(short_recording):
    where_it_can_fork(_check_no_shared_memory, short_recording)


def _check_no_shared_memory(path):
    from twistcap.twist import worker

    rec, config = open_recording(path), load_config(path / "markers.toml")
    shared_memory = worker.SharedMemory

    def no_dev_shm(*args, **kwargs):
        raise FileNotFoundError(2, "No such file or directory", "/dev/shm")  # a container without /dev/shm

    worker.SharedMemory = no_dev_shm
    try:
        pipeline = Pipeline(config, rec.camera, fps=rec.fps, link_process=True)
    finally:
        worker.SharedMemory = shared_memory
    assert pipeline.link_process is None and pipeline.links_in_own_process == 0
    results = [pipeline.step(rec.read(i)) for i in range(3)]
    assert all(len(r.twist) == len(config.twist_links) for r in results)
    pipeline.close()
    with pytest.raises(RuntimeError, match="after close"):  # never a frame with its links silently missing
        pipeline.step(rec.read(3))
