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
    """

    def __init__(self, out: str | Path, *, twist: bool, flush: bool = False) -> None:
        self.out = Path(out)
        self.flush = flush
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
        self.markers.write(result.index, result.time_s, result.markers)
        if self.twist is not None:
            for e in result.twist:
                self.twist.write(result.index, result.time_s, e)
                self.palm.write(result.index, result.time_s, e.link, e.palm, e.palm_origin)
        if self.flush:
            for h in self._handles:
                h.flush()

    def commit(self, session: dict) -> None:
        """Rename the row files into place, then write ``session.json``."""
        self._stack.close()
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
