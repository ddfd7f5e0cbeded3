"""What the worker processes (frame decoders, twist links) share: when they may start, and where a frame's
images lie in a block of shared memory that both sides map."""

from __future__ import annotations

import gc
import multiprocessing
import signal
import sys
import threading
from typing import Callable

import numpy as np


def can_fork() -> bool:
    """Whether worker processes can start here: forked (a spawned child would run the user's script again when
    it has no ``if __name__ == "__main__"`` guard), and only from a process with no other threads (a fork copies
    the locks that other threads hold, not the threads; a notebook's kernel has several)."""
    return ("fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1
            and not multiprocessing.current_process().daemon)  # a daemon (a Dask worker) may have no children


def start(proc: multiprocessing.process.BaseProcess) -> None:
    """Start a forked worker with the parent's objects out of the child's garbage collection (``gc.freeze``): a
    child that collected what the parent had left for the collector would run its destructors, and some wait on
    threads that a fork does not copy (a RealSense playback's waited forever, in a decoder process forked after
    a RealSense file was read). The child's own garbage is collected as usual.

    OpenCV's thread pool is stopped across the fork, so the child runs OpenCV on its own thread: a child forked
    while the pool had threads hung in its first ``cv2.remap`` (a stereo decoder, once in a CI run; 3 of 30 forks
    in a loop that remaps in both, none with the pool stopped). The parent's pool starts again afterwards."""
    cv2 = sys.modules.get("cv2")  # only if something here uses it already
    threads = cv2.getNumThreads() if cv2 is not None else None
    if cv2 is not None:
        cv2.setNumThreads(1)  # 1 (not 0) stops the pthreads pool's threads at once
    gc.freeze()
    try:
        proc.start()
    finally:
        gc.unfreeze()
        if cv2 is not None:
            cv2.setNumThreads(threads)


class FrameLayout:
    """Where a slot's images lie in a shared block: colour (H, W, 3) uint8, points (H, W, 3) float32 and, for
    stereo, the rectified right image (H, W, 3) uint8."""

    def __init__(self, height: int, width: int, stereo: bool) -> None:
        self.shape = (height, width, 3)
        n = height * width * 3
        self.parts = [("color", np.uint8, 0), ("points", np.float32, n)]
        if stereo:
            self.parts.append(("right", np.uint8, 5 * n))
        self.slot_bytes = n * (6 if stereo else 5)

    def views(self, buf, slot: int) -> dict[str, np.ndarray]:
        base = slot * self.slot_bytes
        return {name: np.ndarray(self.shape, dtype, buf, base + offset) for name, dtype, offset in self.parts}

    def write(self, buf, slot: int, frame) -> None:
        """Copy ``frame``'s images into ``slot``."""
        views = self.views(buf, slot)
        views["color"][...] = frame.color
        views["points"][...] = frame.points
        if "right" in views and frame.right is not None:
            views["right"][...] = frame.right

    def read(self, buf, slot: int, names) -> list[np.ndarray]:
        """Read-only copies of the images ``names`` in ``slot`` (read-only as Recording.read gives them: numba
        compiles a kernel again for writable arrays)."""
        views = self.views(buf, slot)
        arrays = [views[name].copy() for name in names]
        del views
        for array in arrays:
            array.setflags(write=False)
        return arrays


def serve(work: Callable[[], None], conn, unpicklable: Callable[[BaseException], BaseException]) -> None:
    """Run ``work`` as a worker process's body. A consumer that has gone ends it quietly; any other error is sent
    to the consumer as ``("error", exc)``, to be raised there at the frame it hit (``unpicklable(exc)`` in its
    place when ``exc`` cannot be pickled). Ctrl-C reaches the whole process group: the consumer decides."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        work()
    except (BrokenPipeError, EOFError, KeyboardInterrupt):
        pass
    except BaseException as exc:
        try:
            conn.send(("error", exc))
        except Exception:
            conn.send(("error", unpicklable(exc)))
