"""The live loop: the newest frame from a source through the pipeline, rows on disk as they come.

A frame that arrives while the previous one is still processed replaces it unseen (dropped and counted, never
queued). However the capture ends (Ctrl-C, SIGTERM, ``duration``, the end of a replay, a camera that stops),
every frame processed so far is in valid markers.csv, twist.csv and palm.csv, and session.json says how it
ended, how many frames were captured, processed and dropped, the achieved rate and the latency.
"""

from __future__ import annotations

import statistics
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .._timing import StageTimer
from ..config import SessionConfig
from ..errors import InputError
from ..results import FrameResult, SessionStats
from .slot import LatestSlot
from .sources import Source


@dataclass(frozen=True)
class LiveResult:
    session: dict
    out: Path
    recording: Path | None


def capture(source: Source, config: SessionConfig, out: str | Path, *, duration_s: float | None = None,
            record: str | Path | None = None, stereo_yaml: str | Path | None = None, preview: bool = False,
            stop: threading.Event | None = None, on_result: Callable[[FrameResult], None] | None = None) -> LiveResult:
    """Capture from ``source`` into ``out`` until stopped, ``duration_s`` passes or the source ends.

    ``record`` (not for RealSense, which records itself with ``rs.recorder``): also write every captured frame
    as a recording. ``on_result`` is called after each frame's rows are written (the tests slow it down on
    purpose to make the loop fall behind).
    """
    from ..io.session_writer import SessionWriter
    from ..pipeline import Pipeline, session_record

    from .._warmup import warm_up

    if duration_s is not None and not duration_s > 0:
        raise InputError(f"duration: must be positive, got {duration_s}")
    warm_up(stereo=source.stereo_q is not None)  # kernels loaded before the first frame, not while the camera's frames pile up
    out = Path(out)
    timer = StageTimer()
    with Pipeline(config, source.camera, stereo_q=source.stereo_q, timer=timer, fps=source.fps) as pipeline:
        stats = SessionStats(config.marker_names, [link.name for link in config.twist_links] if pipeline.twist else [])
        writer = SessionWriter(out, twist=pipeline.twist, flush=True, flows_for=config.marker_names)
        recorder = None
        if record is not None and getattr(source, "recorder", None) is None:
            from .recorder import BackgroundRecorder

            recorder = BackgroundRecorder(record, source, stereo_yaml=stereo_yaml)
        view = None
        if preview:
            from .preview import Preview

            view = Preview.open(source.camera)
        slot = LatestSlot()
        frames, stage = slot, None
        if source.builder is not None:  # raw stereo pairs, built one ahead of the pipeline
            from .stereo_build import StereoBuildStage

            stage = StereoBuildStage(source.builder, slot, source.kind)
            frames = stage.out
        latencies: list[float] = []
        ended = "complete"
        started = time.monotonic()
        clock = None  # the duration counts from when the source delivers (a replay may decode its frames first)
        first_frame_at = None
        try:
            source.start(slot, tap=recorder.add if recorder is not None else None)
            if stage is not None:
                stage.start()
            while True:
                if stop is not None and stop.is_set():
                    ended = "stopped"
                    break
                if duration_s is not None:
                    if clock is None and source.started.is_set():
                        clock = time.monotonic()
                    if clock is not None and time.monotonic() - clock >= duration_s:
                        ended = "duration"
                        break
                item = frames.get(timeout=0.1)
                if item is None:
                    error = _failure(source, stage)
                    if error is not None:
                        ended = f"source failed: {error}"
                        break
                    if frames.closed:
                        ended = "end of source"
                        break
                    continue
                if first_frame_at is None:
                    first_frame_at = item.captured_at
                try:
                    result = pipeline.step(item.frame)
                except KeyboardInterrupt:
                    ended = "stopped"
                    break
                with timer.stage("write"):
                    writer.write(result)
                latencies.append(time.monotonic() - item.captured_at)
                stats.add(result)
                if view is not None and not view.show(item.frame, result):
                    ended = "stopped"  # the preview window was closed
                    break
                if on_result is not None:
                    on_result(result)
        except BaseException:
            source.stop()
            if stage is not None:
                stage.stop()
            writer.abort()
            if recorder is not None:
                recorder.close(keep=False)
            raise
        source.stop()
        if stage is not None:
            stage.stop()
        if view is not None:
            view.close()
        elapsed = time.monotonic() - (first_frame_at or started)
        processed = stats.frames
        captured = slot.delivered + source.missed  # a camera's frames lost before they reached us count too
        live = {"source": source.describe(), "ended": ended, "frames_captured": captured,
                "frames_processed": processed, "frames_dropped": captured - processed,
                "frames_lost_by_driver": source.missed,
                "dropped_fraction": round((captured - processed) / captured, 4) if captured else 0.0,
                "achieved_fps": round(processed / elapsed, 2) if elapsed > 0 else 0.0,
                "latency_ms": _latency(latencies)}
        if stage is not None:
            live["stereo_pairs_matched"] = stage.built
        recorded = None
        if recorder is not None:
            recorded = recorder.close(keep=True)
            live["recording"] = {"path": str(recorded) if recorded else None, "frames": recorder.written,
                                 "frames_left_out": recorder.skipped}
        elif getattr(source, "recorder", None) is not None:
            live["recording"] = {"path": str(source.record_path), "format": "rs.recorder"}
            recorded = Path(source.record_path)
        facts = {**source.describe(), "frames": slot.delivered}
        session = session_record(facts, config, pipeline, processed, stats.quality(),
                                 ended="complete" if ended in ("complete", "end of source") else
                                 ("error" if ended.startswith("source failed") else "stopped"),
                                 extra={"live": live, "markers_smoothed": False,
                                        "twist_final_profile": False})
        writer.commit(session)
        error = _failure(source, stage)
        if error is not None:  # everything processed is saved; now say what went wrong
            raise error if isinstance(error, InputError) else InputError(f"{source.kind}: {error}")
        return LiveResult(session, out, recorded)


def _failure(source: Source, stage) -> Exception | None:
    return source.error if source.error is not None else (stage.error if stage is not None else None)


def _latency(values: list[float]) -> dict:
    if not values:
        return {}
    ms = sorted(v * 1000 for v in values)
    return {"median": round(statistics.median(ms), 1), "p95": round(ms[int(0.95 * (len(ms) - 1))], 1),
            "max": round(ms[-1], 1)}
