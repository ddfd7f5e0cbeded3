"""Twist links in a process of their own, so that a frame's links use both cores.

Threads would not do: the links' Python work contends for the interpreter lock (docs/history.md, 2026-12-16).
A forked process holds the links it was given. Per frame the pipeline copies the frame's images into a block of
shared memory (about a millisecond; pickled, 4.6 MB would cost more than decoding) and sends the markers; the
process updates its links while the pipeline updates its own, and sends the estimates back. A link reads the
same in either process: each converts its colour planes inside its own box (:meth:`LinkTwist.prepare`).
"""

from __future__ import annotations

import multiprocessing
import time
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from .._fork import FrameLayout, can_fork, serve, start
from ..types import CameraModel, Frame, MarkerObservation
from .tracker import LinkTwist, TwistEstimate


def _serve(links: list[LinkTwist], stereo_q: np.ndarray | None, shm: SharedMemory, layout: FrameLayout,
           conn) -> None:
    """The link process (forked: ``shm`` is the pipeline's block, mapped here too): a frame per message, its
    estimates back, until told to stop."""

    def work() -> None:
        while (message := conn.recv()) is not None:
            index, time_s, has_right, observations = message
            names = ("color", "points", "right") if has_right else ("color", "points")
            frame = Frame(index, time_s, *layout.read(shm.buf, 0, names))
            t0 = time.process_time()
            estimates = tuple(link.update(link.prepare(frame, observations, stereo_q), observations)
                              for link in links)
            conn.send(("estimates", estimates, time.process_time() - t0))

    serve(work, conn, lambda exc: RuntimeError(f"twist link process: {exc.__class__.__name__}: {exc}"))


class LinkProcess:
    """``links`` updated in a forked process (construct it from the process's only thread: see
    :func:`~twistcap._fork.can_fork`). :meth:`submit` a frame, work meanwhile, then :meth:`collect` its
    estimates; :meth:`close` stops the process and frees the shared block."""

    def __init__(self, links: list[LinkTwist], camera: CameraModel, stereo_q: np.ndarray | None = None) -> None:
        if not can_fork():
            raise RuntimeError("LinkProcess: no fork here (see twistcap._fork.can_fork)")
        self.names = [link.link.name for link in links]
        self.layout = FrameLayout(camera.height, camera.width, stereo_q is not None)
        self.shm: SharedMemory | None = SharedMemory(create=True, size=self.layout.slot_bytes)
        self.shm_name = self.shm.name
        self.cpu_seconds = 0.0  # the process's own time in its links
        self._pending = False
        here, there = multiprocessing.get_context("fork").Pipe()
        self.proc = multiprocessing.get_context("fork").Process(
            target=_serve, args=(links, stereo_q, self.shm, self.layout, there), name="twistcap-links",
            daemon=True)
        try:
            start(self.proc)
        except BaseException:
            self.close()
            raise
        there.close()
        self.conn = here

    def submit(self, frame: Frame, observations: dict[str, MarkerObservation]) -> None:
        if self._pending:  # the last frame's estimates were never collected (it was interrupted)
            self.collect()
        self.layout.write(self.shm.buf, 0, frame)
        try:
            self.conn.send((frame.index, frame.time_s, frame.right is not None, observations))
        except OSError:  # the process has gone
            raise self._stopped() from None
        self._pending = True

    def collect(self) -> tuple[TwistEstimate, ...]:
        try:
            message = self.conn.recv()
        except (EOFError, OSError):
            raise self._stopped() from None
        self._pending = False
        if message[0] == "error":
            raise message[1]
        self.cpu_seconds += message[2]
        return message[1]

    def _stopped(self) -> RuntimeError:
        self.proc.join(timeout=5)
        return RuntimeError(f"the twist link process stopped (exit code {self.proc.exitcode})")

    def close(self) -> None:
        if getattr(self, "conn", None) is not None:
            try:
                self.conn.send(None)
            except OSError:
                pass
            self.conn.close()
            self.conn = None
        if self.proc.pid is not None:
            self.proc.join(timeout=5)
            if self.proc.is_alive():
                self.proc.terminate()
                self.proc.join()
        if self.shm is not None:
            self.shm.close()
            self.shm.unlink()
            self.shm = None
