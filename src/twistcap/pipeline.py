"""Composes the stages, one frame at a time: markers, then the invisible markers' flow and the twist.

:class:`Pipeline` holds the stateful stages and turns a :class:`~twistcap.types.Frame` into a
:class:`~twistcap.results.FrameResult`; :func:`process` runs it over a recording as an iterator, and
:func:`run` collects the stream into a :class:`~twistcap.results.RunResult`, writing the output folder
when asked. Live capture, the viewer and batch processing are all consumers of the same stream.
"""

from __future__ import annotations

import hashlib
import json
import threading
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from . import __version__
from ._configload import to_dict
from ._timing import StageTimer
from .config import SessionConfig
from .errors import InputError
from .io import prefetch
from .io.prefetch import DecodedFrames
from .io.recording import Recording
from .results import FrameResult, ResultCollector, RunResult, SessionStats
from .types import CameraModel, Frame

Progress = Callable[[int, int], None]


class Pipeline:
    """The per-frame processor of a session.

    Parameters
    ----------
    config
        The session configuration (markers, links, stage settings).
    camera
        The camera the frames' point maps are expressed in.
    stereo_q
        Stereo sessions: the rectified pair's 4x4 disparity-to-depth matrix (frames then carry ``right``).
    twist
        Measure the twist links (default: when the configuration has any).
    baseline
        Markers by full-frame detection without prediction (a comparison baseline), no twist.
    timer
        Where per-stage times are booked (a fresh :class:`StageTimer` by default).
    fps
        The nominal frame rate: the time step of the stages' filters (frames may come with gaps).
    link_process
        Update every other twist link in a process of its own (:class:`~twistcap.twist.worker.LinkProcess`),
        beside the ones updated here; default: when there are two links or more and a process can be forked
        here (:func:`~twistcap._fork.can_fork`). The results are the same either way.

    The markers, then the links, run in the calling thread; threads for the links would contend for the
    interpreter lock, hence the link process. Decoding has processes (or a thread) of its own
    (:class:`~twistcap.io.prefetch.DecodedFrames`). :meth:`close` (or ``with``) stops the link process.
    """

    def __init__(self, config: SessionConfig, camera: CameraModel, *, stereo_q: np.ndarray | None = None,
                 twist: bool | None = None, baseline: bool = False, timer: StageTimer | None = None,
                 fps: float = 30.0, link_process: bool | None = None) -> None:
        from ._fork import can_fork
        from .markers import FullFrameDetector, MarkerTracker
        from .twist import LinkTwist
        from .twist.worker import LinkProcess

        self.config = config
        self.camera = camera
        self.stereo_q = stereo_q
        self.timer = timer or StageTimer()
        self.twist = bool(config.twist_links) if twist is None else twist
        if self.twist and not config.twist_links:
            raise InputError("config: no [[link]] with twist = true; nothing to measure")
        if baseline and self.twist:
            raise InputError("the full-frame baseline tracks markers only (no twist)")
        self.baseline = baseline
        self.markers = FullFrameDetector(config, camera) if baseline else \
            MarkerTracker(config, camera, stereo_q=stereo_q, fps=fps)
        stereo = stereo_q is not None
        self.links = [LinkTwist(link, config, camera, stereo=stereo) for link in config.twist_links] \
            if self.twist else []
        if link_process is None:
            link_process = len(self.links) >= 2 and can_fork()
        self.link_process = None
        if link_process and self.links[1:]:
            try:
                self.link_process = LinkProcess(self.links[1::2], camera, stereo_q)
            except OSError:  # no shared memory or no process to spare here: the links stay in this process
                pass
        self._closed = False
        self._here = self.links[0::2] if self.link_process is not None else self.links
        self.links_in_own_process = len(self.links) - len(self._here)  # session.json's timing

    def step(self, frame: Frame) -> FrameResult:
        """Process one frame (frames must come in time order)."""
        if self._closed:
            raise RuntimeError("Pipeline.step after close(): its link process has stopped")
        with self.timer.stage("markers"):
            observations = tuple(self.markers.update(frame))
        estimates: tuple = ()
        if self.links:
            obs = {o.name: o for o in observations}
            if self.link_process is not None:
                self.link_process.submit(frame, obs)
            here = []
            for link in self._here:
                with self.timer.stage("flow_prepare"):
                    ff = link.prepare(frame, obs, self.stereo_q)
                with self.timer.stage("flow_and_twist"):
                    here.append(link.update(ff, obs))
            if self.link_process is None:
                estimates = tuple(here)
            else:
                with self.timer.stage("link_process_wait"):
                    there = iter(self.link_process.collect())
                here = iter(here)
                estimates = tuple(next(there) if k % 2 else next(here) for k in range(len(self.links)))
        return FrameResult(frame.index, frame.time_s, observations, estimates)

    def close(self) -> None:
        """Stop the link process (if any); the pipeline processes no more frames."""
        self._closed = True
        if self.link_process is not None:
            self.link_process.close()
            self.link_process = None

    def __enter__(self) -> "Pipeline":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stream(self, frames: Iterable[Frame]) -> Iterator[FrameResult]:
        """The results of ``frames`` in order."""
        for frame in frames:
            yield self.step(frame)

    @property
    def command(self) -> str:
        return "run" if self.twist else ("track-baseline" if self.baseline else "track")

    def settings(self) -> dict:
        """The sensor-dependent settings this session resolved (session.json's ``twist_for_sensor``)."""
        if not self.links:
            return {}
        c = self.links[0].config
        stereo = self.stereo_q is not None
        return {"twist_method": self.config.twist.method,
                "twist_for_sensor": {"sensor": "stereo" if stereo else "rgbd", "fit_space": c.fit_space,
                                     "frame_gap": c.frame_gap, "keyframe_max_deg": c.keyframe_max_deg,
                                     "depth_memory_frames": c.depth_memory_frames,
                                     "limb_filter": c.limb_filter, "axis": c.axis,
                                     "lk_mask": self.config.flow.lk_mask_for(stereo),
                                     "lk_fb_average": self.config.flow.lk_fb_average_for(stereo)}}


def process(recording: Recording, config: SessionConfig, *, twist: bool | None = None, baseline: bool = False,
            timer: StageTimer | None = None) -> Iterator[FrameResult]:
    """Per-frame results of ``recording``, one at a time, as its frames are decoded (ahead, in a process or a
    thread of their own: :class:`~twistcap.io.prefetch.DecodedFrames`).

    >>> import twistcap
    >>> rec = twistcap.open_recording(getfixture("example_recording"))
    >>> config = twistcap.load_config(rec.path / "markers.toml")
    >>> first = next(twistcap.process(rec, config))
    >>> first.marker("R_WRIST").state, len(first.twist)
    ('tracked', 2)
    """
    timer = timer or StageTimer()
    with Pipeline(config, recording.camera, stereo_q=recording.stereo_q, twist=twist, baseline=baseline,
                  timer=timer, fps=recording.fps, link_process=_link_process_for(recording)) as pipeline:
        yield from pipeline.stream(DecodedFrames(recording, timer))


def _link_process_for(recording: Recording) -> bool | None:
    """A short recording keeps its links in the pipeline's process: a link process loads its own compiled kernels
    (about 0.8 s of CPU), which 12 frames do not win back."""
    return None if len(recording) >= prefetch.MIN_FRAMES_FOR_PROCESSES else False


def config_hash(config: SessionConfig) -> str:
    """A short hash of the resolved configuration (what batch compares to decide whether to run again)."""
    text = json.dumps(to_dict(config), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def session_record(recording_facts: dict, config: SessionConfig, pipeline: Pipeline, frames: int, quality: dict,
                   *, ended: str, extra: dict | None = None) -> dict:
    """The contents of session.json."""
    record = {"twistcap_version": __version__, "command": pipeline.command, "recording": recording_facts,
              "frames_processed": frames, "ended": ended, "config": to_dict(config),
              "config_hash": config_hash(config), "timing": pipeline.timer.report(frames), "quality": quality}
    record["timing"]["links_in_own_process"] = pipeline.links_in_own_process
    record.update(pipeline.settings())
    record.update(extra or {})
    return record


def run(recording: Recording, config: SessionConfig, out: str | Path | None = None, *, twist: bool | None = None,
        baseline: bool = False, progress: Progress | None = None, stop: threading.Event | None = None,
        smooth: bool = True, save_flows: bool = True) -> RunResult:
    """The main job: markers, invisible-marker flow and twist over a whole recording.

    Parameters
    ----------
    out
        Output folder: ``markers.csv``, ``twist.csv``, ``palm.csv`` and ``session.json`` (docs/formats.md) are
        written there, each appearing whole or not at all. None: results in memory only.
    twist
        Measure the twist links (default: when the configuration has any); False tracks markers only.
    stop
        Checked between frames: once set, the run ends after the current frame and keeps everything processed
        so far (session.json says ``"ended": "stopped"``). Ctrl-C during a run does the same.
    smooth
        The whole recording is at hand: smooth each marker's distance along its ray both ways
        (:func:`twistcap.markers.smoothing.smooth_trajectories`) before writing markers.csv, and carry every
        frame's twist to the link's ``to`` end with the twist profile learnt by the end of the recording
        (:mod:`twistcap.twist.hindsight`); the per-frame stream (:func:`process`, live capture) has the causal
        filter and the profile learnt so far only.
    save_flows
        Also write ``flows.npz`` (the invisible markers' flows, decimated, for the viewer and the overlay video).

    >>> import twistcap
    >>> rec = twistcap.open_recording(getfixture("example_recording"))
    >>> result = twistcap.run(rec, twistcap.load_config(rec.path / "markers.toml"))
    >>> result.markers.shape, sorted(result.twist)
    ((12, 6, 3), ['L_FOREARM', 'R_FOREARM'])
    """
    timer = StageTimer()
    with Pipeline(config, recording.camera, stereo_q=recording.stereo_q, twist=twist, baseline=baseline,
                  timer=timer, fps=recording.fps, link_process=_link_process_for(recording)) as pipeline:
        stats = SessionStats(config.marker_names,
                             [link.name for link in config.twist_links] if pipeline.twist else [])
        collector = ResultCollector(config.marker_names)
        writer = None
        if out is not None:
            from .io.session_writer import SessionWriter

            writer = SessionWriter(out, twist=pipeline.twist, smooth_markers=smooth, defer_twist=smooth,
                                   flows_for=config.marker_names if save_flows else None)
        decoded = DecodedFrames(recording, timer)
        frames = iter(decoded)
        results = pipeline.stream(frames)
        ended = "complete"
        try:
            while True:
                if stop is not None and stop.is_set():
                    ended = "stopped"
                    break
                try:
                    result = next(results)
                except StopIteration:
                    break
                except KeyboardInterrupt:  # the frame in hand is dropped; everything before it is kept
                    ended = "stopped"
                    break
                with timer.stage("write"):
                    if writer is not None:
                        writer.write(result)
                    collector.add(result)
                stats.add(result)
                if progress:
                    progress(stats.frames, len(recording))
            with timer.stage("smooth"):
                if smooth:
                    collector.smooth(recording.fps)
                    collector.carry_with_final_profile()
            session = session_record(recording.describe(), config, pipeline, stats.frames, stats.quality(),
                                     ended=ended, extra={"markers_smoothed": smooth, "twist_final_profile": smooth})
            session["timing"]["decode_seconds_per_reader"] = round(decoded.reader_seconds, 4)
            session["timing"]["decoded_in"] = decoded.decoded_in
            if writer is not None:
                writer.commit(session, markers=collector.smoothed if smooth else None,
                              twist=collector.estimates if smooth else None)
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        finally:
            results.close()
            frames.close()  # stops the readers
        return collector.finish(session, Path(out) if out is not None else None)


def track(recording: Recording, config: SessionConfig, out: str | Path | None = None, *, baseline: bool = False,
          progress: Progress | None = None, stop: threading.Event | None = None) -> RunResult:
    """Markers only (``markers.csv`` and ``session.json``); ``baseline`` detects in the full frame without
    prediction, for comparison."""
    return run(recording, config, out, twist=False, baseline=baseline, progress=progress, stop=stop)


__all__ = ["Pipeline", "config_hash", "process", "run", "session_record", "track"]
