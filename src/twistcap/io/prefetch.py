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


class DecodedFrames:
    """The frames of a recording, decoded ahead (:func:`prefetch`). The consumer's waiting is booked in
    ``timer`` as ``decode_wait``; the decoding itself, on the other core, in ``reader_seconds``."""

    def __init__(self, recording: Recording, timer: StageTimer | None = None, *, start: int = 0) -> None:
        self.recording = recording
        self.timer = timer or StageTimer()
        self.start = start
        self.reader_seconds = 0.0

    def _read(self) -> Iterator[Frame]:
        for position in range(self.start, len(self.recording)):
            t0 = time.perf_counter()
            frame = self.recording.read(position)
            self.reader_seconds += time.perf_counter() - t0
            yield frame

    def __iter__(self) -> Iterator[Frame]:
        frames = prefetch(self._read())
        try:
            while True:
                with self.timer.stage("decode_wait"):
                    frame = next(frames, None)
                if frame is None:
                    return
                yield frame
        finally:
            frames.close()
