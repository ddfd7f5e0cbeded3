"""Decode frames ahead in a background thread, so that decoding frame t+1 overlaps processing frame t."""

from __future__ import annotations

import queue
import threading
import time
from typing import Iterator

from .._timing import StageTimer
from ..types import Frame
from .recording import Recording

_DONE = object()
MIN_FRAMES_FOR_PROCESSES = 30
DECODER_NICENESS = 10


def prefetch(frames: Iterator[Frame], depth: int = 3) -> Iterator[Frame]:
    """Yield ``frames`` decoded up to ``depth`` ahead in a reader thread (image decoding releases the GIL, so
    it runs on the second core). An error in the reader is re-raised in the caller, at the frame it hit."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def worker() -> None:
        try:
            for frame in frames:
                while not stop.is_set():
                    try:
                        q.put(frame, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(_DONE)
        except BaseException as exc:  # handed to the consumer
            q.put(exc)

    thread = threading.Thread(target=worker, name="twistcap-decode", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)  # never leave a decoder running into interpreter shutdown


def read_in_parallel(recording: Recording, positions: range, workers: int) -> Iterator[Frame]:
    """The frames at ``positions`` in order, each read by one of ``workers`` threads (a stereo frame's
    rectification and matching take longer than the pipeline's own work, and OpenCV releases the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="twistcap-read") as pool:
        pending: list = []
        todo = iter(positions)
        try:
            for position in todo:
                pending.append(pool.submit(recording.read, position))
                if len(pending) >= 2 * workers:
                    yield pending.pop(0).result()
            while pending:
                yield pending.pop(0).result()
        finally:
            for future in pending:
                future.cancel()


class DecodedFrames:
    """The frames of a recording, decoded ahead: in processes of their own where they can start
    (:mod:`~twistcap.io.decoder`), else in a reader thread (:func:`prefetch`). The processes start here, so
    construct it in the thread that is the process's only one and iterate it anywhere; :meth:`close` stops the
    readers (the end of an iteration does too). The consumer's waiting is booked in ``timer`` as
    ``decode_wait``; the decoding itself, on the other core, in ``reader_seconds`` (per reader). Stereo
    recordings have two readers (their frames cost more to build than to process).

    ``behind_pipeline``: the decoder processes give way on a busy core. They are ahead by a few frames while the
    pipeline's processes wait on each other every frame (two-arm RGB-D `run` with its link process: 21-23 ->
    23-25 frames/s). A replay stands in for a camera, which keeps its own time, and passes False.
    """

    def __init__(self, recording: Recording, timer: StageTimer | None = None, *, start: int = 0,
                 readers: int | None = None, processes: bool | None = None, behind_pipeline: bool = True) -> None:
        from .._fork import can_fork
        from .decoder import ProcessDecoder

        self.recording = recording
        self.timer = timer or StageTimer()
        self.start = start
        self.readers = readers if readers is not None else (2 if recording.stereo_q is not None else 1)
        if processes is None:  # a short recording is read before processes would have started
            processes = (recording.decodes_in_processes and len(recording) - start >= MIN_FRAMES_FOR_PROCESSES
                         and can_fork())
        self.processes = processes
        self.reader_seconds = 0.0
        self._decoder = ProcessDecoder(recording, range(start, len(recording)), self.readers, self._book,
                                       niceness=DECODER_NICENESS if behind_pipeline else 0) if processes else None

    @property
    def decoded_in(self) -> str:
        """Where the frames are decoded, e.g. "1 process", "2 threads" (session.json's ``timing``)."""
        if self.processes:
            return f"{self.readers} process{'es' if self.readers > 1 else ''}"
        return f"{self.readers} thread{'s' if self.readers > 1 else ''}"

    def _book(self, seconds: float) -> None:
        self.reader_seconds += seconds / self.readers

    def _read(self) -> Iterator[Frame]:
        positions = range(self.start, len(self.recording))
        if self.readers > 1:
            t0 = time.perf_counter()
            yield from read_in_parallel(self.recording, positions, self.readers)
            self.reader_seconds = time.perf_counter() - t0  # wall time of the readers, not their sum
            return
        for position in positions:
            t0 = time.perf_counter()
            frame = self.recording.read(position)
            self.reader_seconds += time.perf_counter() - t0
            yield frame

    def __iter__(self) -> Iterator[Frame]:
        frames = iter(self._decoder) if self._decoder is not None else prefetch(self._read())
        try:
            while True:
                with self.timer.stage("decode_wait"):
                    frame = next(frames, None)
                if frame is None:
                    return
                yield frame
        finally:
            frames.close()
            self.close()

    def close(self) -> None:
        """Stop the decoder processes (if any), also when the frames were never iterated."""
        if self._decoder is not None:
            self._decoder.close()
