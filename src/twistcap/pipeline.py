"""Composes the stages: frames in, session results out, one frame at a time.

``track`` runs the marker stage alone; ``run`` (markers, flow and twist) is the main job.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

from . import __version__
from ._configload import to_dict
from ._timing import StageTimer
from .config import SessionConfig
from .io.atomic import atomic_file
from .io.recording import Recording
from .io.results import MarkerCsvWriter, write_session
from .types import Frame

Progress = Callable[[int, int], None]


def timed_frames(recording: Recording, timer: StageTimer) -> Iterator[Frame]:
    """Frames of ``recording``, with decoding time booked as the stage ``decode``."""
    it = iter(recording)
    while True:
        with timer.stage("decode"):
            frame = next(it, None)
        if frame is None:
            return
        yield frame


def marker_quality(counts: dict[str, int], frames: int) -> dict:
    return {name: {"tracked_frames": n, "tracked_fraction": round(n / max(frames, 1), 4)} for name, n in counts.items()}


def track(recording: Recording, config: SessionConfig, out: str | Path, *, baseline: bool = False,
          progress: Progress | None = None) -> dict:
    """Track the markers of ``config`` through ``recording``; write ``out/markers.csv`` and ``out/session.json``.

    ``baseline`` uses the full-frame detector (no prediction) instead of the window tracker.
    """
    from .markers import FullFrameDetector, MarkerTracker

    out = Path(out)
    timer = StageTimer()
    detector = (FullFrameDetector if baseline else MarkerTracker)(config, recording.camera)
    counts = {m.name: 0 for m in config.marker}
    n = 0
    with atomic_file(out / "markers.csv", newline="") as handle:
        writer = MarkerCsvWriter(handle)
        for frame in timed_frames(recording, timer):
            with timer.stage("markers"):
                observations = detector.update(frame)
            with timer.stage("write"):
                writer.write(frame.index, frame.time_s, observations)
            for o in observations:
                counts[o.name] += o.state == "tracked"
            n += 1
            if progress:
                progress(n, len(recording))
    session = _session(recording, config, "track-baseline" if baseline else "track", timer, n,
                       {"markers": marker_quality(counts, n)})
    write_session(out / "session.json", session)
    return session


def _session(recording: Recording, config: SessionConfig, command: str, timer: StageTimer, frames: int,
             quality: dict) -> dict:
    return {"twistcap_version": __version__, "command": command, "recording": recording.describe(),
            "frames_processed": frames, "config": to_dict(config), "timing": timer.report(frames),
            "quality": quality}

