"""A one-frame mailbox between a camera thread and the processing loop: a new frame replaces one that was not
taken yet (that frame is dropped and counted), so a slow consumer never builds a queue."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from ..types import Frame


@dataclass(frozen=True)
class Captured:
    """A frame as a source delivered it: ``captured_at`` is :func:`time.monotonic` when it arrived; ``raw``
    holds what a recorder writes (the sensor's own images: colour and raw depth, or the two stereo views).
    A stereo source delivers its raw views only (``frame`` None); the frame is built from them when the
    pipeline is ready for it (:mod:`~twistcap.live.stereo_build`)."""

    frame: Frame | None
    captured_at: float
    raw: tuple = ()
    index: int = -1  # the camera's frame number and time (the frame's, when there is one)
    time_s: float = float("nan")

    def __post_init__(self) -> None:
        if isinstance(self.frame, Frame):
            object.__setattr__(self, "index", self.frame.index)
            object.__setattr__(self, "time_s", self.frame.time_s)


class LatestSlot:
    """Holds at most one frame; ``put`` overwrites (counting a drop), ``get`` waits for the next one."""

    def __init__(self) -> None:
        self._item: Captured | None = None
        self._cond = threading.Condition()
        self._closed = False
        self.delivered = 0  # frames put
        self.dropped = 0  # frames overwritten before they were taken

    def put(self, item: Captured) -> None:
        with self._cond:
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self.delivered += 1
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        """The source has ended (frames may still be waiting)."""
        return self._closed

    def close(self) -> None:
        """No more frames: ``get`` returns None once the slot is empty."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def wait_taken(self, timeout: float) -> bool:
        """Wait until the slot is empty (its frame taken) or closed; False after ``timeout`` seconds."""
        with self._cond:
            return self._cond.wait_for(lambda: self._item is None or self._closed, timeout)

    def get(self, timeout: float | None = None) -> Captured | None:
        """The newest frame not yet taken; None when closed and empty, or after ``timeout`` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._item is None and not self._closed:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining if remaining is not None else 0.5)
            item, self._item = self._item, None
            self._cond.notify_all()  # a producer may wait for the slot to be taken
            return item
