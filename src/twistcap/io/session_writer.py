"""The output folder of a session, written as a consumer of the per-frame stream.

Rows go to temporary files as frames arrive; :meth:`SessionWriter.commit` renames them and writes
``session.json`` last, so a folder with a session.json holds complete outputs. :meth:`SessionWriter.abort`
(or an exception inside the ``with`` block) removes the temporary files and leaves the folder as it was.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from .atomic import atomic_file
from .results import MarkerCsvWriter, PalmCsvWriter, TwistCsvWriter, write_session


class SessionWriter:
    """Write ``markers.csv`` (and, with twist links, ``twist.csv`` and ``palm.csv``) into ``out``.

    Parameters
    ----------
    out
        Output folder (created when missing).
    twist
        Whether the session measures twist (writes twist.csv and palm.csv).
    flush
        Flush every frame's rows to the operating system (live capture: rows are on disk as they come).
    smooth_markers
        markers.csv is written at :meth:`commit` from the positions given there (the two-way smoothed ones of a
        whole recording) instead of row by row.
    defer_twist
        twist.csv and palm.csv are written at :meth:`commit` from the estimates given there (a whole recording's,
        read again with its final twist profile) instead of row by row.
    flows_for
        Marker names: also keep the flows, search windows and votes of every frame for flows.npz
        (:mod:`twistcap.io.flows`), written at :meth:`commit`.
    """

    def __init__(self, out: str | Path, *, twist: bool, flush: bool = False, smooth_markers: bool = False,
                 defer_twist: bool = False, flows_for: list[str] | None = None) -> None:
        self.out = Path(out)
        self.flows = None
        if flows_for is not None:
            from .flows import FlowRecorder

            self.flows = FlowRecorder(flows_for)
        self.flush = flush
        self.deferred: list[tuple] | None = [] if smooth_markers else None
        self.defer_twist = defer_twist
        self.frames: list[tuple[int, float]] = []  # (index, time) of each frame whose twist rows wait for commit
        self._stack = contextlib.ExitStack()
        self._handles = [self._stack.enter_context(atomic_file(self.out / "markers.csv", newline=""))]
        self.markers = MarkerCsvWriter(self._handles[0])
        self.twist = self.palm = None
        if twist:
            th = self._stack.enter_context(atomic_file(self.out / "twist.csv", newline=""))
            ph = self._stack.enter_context(atomic_file(self.out / "palm.csv", newline=""))
            self._handles += [th, ph]
            self.twist, self.palm = TwistCsvWriter(th), PalmCsvWriter(ph)
        self.done = False

    def write(self, result) -> None:
        """Rows of one :class:`twistcap.results.FrameResult`."""
        if self.flows is not None:
            self.flows.add(result)
        if self.deferred is not None:
            self.deferred.append((result.index, result.time_s, result.markers))
        else:
            self.markers.write(result.index, result.time_s, result.markers)
        if self.twist is not None:
            if self.defer_twist:
                self.frames.append((result.index, result.time_s))
            else:
                self._write_twist(result.index, result.time_s, result.twist)
        if self.flush:
            for h in self._handles:
                h.flush()

    def _write_twist(self, index: int, time_s: float, estimates) -> None:
        for e in estimates:
            self.twist.write(index, time_s, e)
            self.palm.write(index, time_s, e.link, e.palm, e.palm_origin)

    def commit(self, session: dict, markers=None, twist=None) -> None:
        """Rename the row files into place, then write ``session.json``. ``markers`` (T, N, 3): the positions of
        deferred marker rows, in the order the frames came; ``twist``: the deferred twist rows, one sequence of
        TwistEstimates per frame in that order."""
        if self.twist is not None and self.defer_twist:
            if twist is None or len(twist) != len(self.frames):
                raise ValueError("SessionWriter.commit: the deferred twist rows need one entry per frame")
            for (index, time_s), estimates in zip(self.frames, twist):
                self._write_twist(index, time_s, estimates)
        if self.deferred is not None:
            from dataclasses import replace

            for k, (index, time_s, observations) in enumerate(self.deferred):
                rows = observations if markers is None else \
                    [replace(o, position=markers[k, i]) if o.tracked else o for i, o in enumerate(observations)]
                self.markers.write(index, time_s, rows)
        self._stack.close()
        if self.flows is not None:
            self.flows.save(self.out / "flows.npz")
        write_session(self.out / "session.json", session)
        self.done = True

    def abort(self) -> None:
        """Remove the temporary files; nothing of this session is left in ``out``."""
        if not self.done:
            self.done = True
            self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if not self.done:
            self.abort()
        return False
