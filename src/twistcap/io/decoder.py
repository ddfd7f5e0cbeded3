"""Decoding in processes of their own, the frames handed over through shared memory.

A decoder thread in the pipeline's own process contends with it for the interpreter lock: measured on a two-arm
RGB-D recording, the pipeline's thread then needed 49 ms of CPU per frame instead of 33, and decoding 24 ms
instead of 15. In a process of its own each keeps its own pace. Frames are not pickled back (4.6 MB each costs
the receiver more than decoding): each decoder writes into slots of one shared-memory block, and the consumer
copies a frame out (about a millisecond) and hands the slot back.
"""

from __future__ import annotations

import multiprocessing
import os
import time
import weakref
from multiprocessing.shared_memory import SharedMemory
from typing import Callable, Iterator, Sequence


from .._fork import FrameLayout, can_fork, serve, start
from ..errors import InputError
from ..types import Frame
from .recording import Recording

SLOTS = 3  # frames each decoder may have decoded ahead


def _decode(recording: Recording, positions: Sequence[int], shm: SharedMemory, layout: FrameLayout, first_slot: int,
            conn, niceness: int) -> None:
    """A decoder process (forked: ``shm`` is the consumer's block, mapped here too): the frames at
    ``positions`` into slots ``first_slot ..``, a message each; then it waits to be told to stop."""
    os.nice(niceness)

    def work() -> None:
        free = SLOTS
        for k, position in enumerate(positions):
            while free == 0:
                if conn.recv() is None:
                    return
                free += 1
            t0 = time.perf_counter()
            frame = recording.read(position)
            seconds = time.perf_counter() - t0
            if frame.color.shape != layout.shape or frame.points.shape != layout.shape:
                raise InputError(f"{recording.path}: frame position {position} is {frame.color.shape[1]}x"
                                 f"{frame.color.shape[0]}, the camera {layout.shape[1]}x{layout.shape[0]}")
            slot = first_slot + k % SLOTS
            layout.write(shm.buf, slot, frame)
            conn.send(("frame", slot, frame.index, frame.time_s, frame.right is not None, seconds))
            free -= 1
        while conn.recv() is not None:
            pass

    serve(work, conn, lambda exc: InputError(f"{recording.path}: {exc.__class__.__name__}: {exc}"))


class ProcessDecoder:
    """The frames at ``positions`` in order, decoded by ``workers`` forked processes (worker i reads every
    ``workers``-th), which start here: construct it from the process's only thread. Iterate once; ``close``
    (or the end of the iteration) stops the workers and frees the shared block. ``book`` is told each frame's
    decoding time (seconds). ``niceness`` > 0 lowers the workers' priority (``os.nice``)."""

    def __init__(self, recording: Recording, positions: Sequence[int], workers: int = 1,
                 book: Callable[[float], None] | None = None, niceness: int = 0) -> None:
        if not can_fork():
            raise RuntimeError("ProcessDecoder: no fork here (see twistcap._fork.can_fork)")
        self.recording = recording
        self.positions = list(positions)
        self.book = book
        workers = max(1, min(workers, len(self.positions)))
        self.layout = FrameLayout(recording.camera.height, recording.camera.width, recording.stereo_q is not None)
        ctx = multiprocessing.get_context("fork")
        self.shm = SharedMemory(create=True, size=max(1, workers * SLOTS * self.layout.slot_bytes))
        self.conns, self.procs = [], []
        # A decoder dropped without close() (never iterated) still stops its processes and frees its block
        self._finalizer = weakref.finalize(self, _stop_workers, self.conns, self.procs, self.shm, os.getpid())
        try:
            for i in range(workers):
                here, there = ctx.Pipe()
                proc = ctx.Process(target=_decode, args=(recording, self.positions[i::workers], self.shm,
                                                         self.layout, i * SLOTS, there, niceness),
                                   name=f"twistcap-decode-{i}", daemon=True)
                start(proc)
                there.close()
                self.conns.append(here)
                self.procs.append(proc)
        except BaseException:
            self.close()
            raise

    def __iter__(self) -> Iterator[Frame]:
        try:
            workers = len(self.conns)
            for k, position in enumerate(self.positions):
                i = k % workers
                try:
                    message = self.conns[i].recv()
                except (EOFError, OSError):  # closed or reset: the process has gone
                    raise self._stopped(i, position) from None
                if message[0] == "error":
                    raise message[1]
                _, slot, index, time_s, has_right, decode_s = message
                names = ("color", "points", "right") if has_right else ("color", "points")
                frame = Frame(index, time_s, *self.layout.read(self.shm.buf, slot, names))
                try:
                    self.conns[i].send("release")  # the slot may be written again
                except OSError:
                    # the worker has gone; a message it sent first (its next frame, or the error that stopped
                    # it) is still in the pipe, and the next ``recv`` raises either that or its exit
                    pass
                if self.book is not None:
                    self.book(decode_s)
                yield frame
        finally:
            self.close()

    def _stopped(self, worker: int, position: int) -> InputError:
        self.procs[worker].join(timeout=5)
        return InputError(f"{self.recording.path}: the decoder process stopped at frame position {position} "
                          f"(exit code {self.procs[worker].exitcode})")

    def close(self) -> None:
        self._finalizer()  # once: later calls do nothing
        self.conns, self.procs, self.shm = [], [], None


def _stop_workers(conns: list, procs: list, shm: SharedMemory, owner: int) -> None:
    """Tell the decoder processes to stop, wait for them (terminate one that does not), free the block; only in
    the process that started them (a process forked later, such as the link process, inherits the finalizer)."""
    if os.getpid() != owner:
        return
    for conn in conns:
        try:
            conn.send(None)
        except OSError:
            pass
        conn.close()
    for proc in procs:
        proc.join(timeout=5)
        if proc.is_alive():
            proc.terminate()
            proc.join()
    conns.clear()
    procs.clear()
    shm.close()
    shm.unlink()
