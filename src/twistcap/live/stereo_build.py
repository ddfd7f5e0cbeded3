"""Stereo frames built one ahead of the pipeline. A stereo camera delivers raw views; rectifying and matching a
pair (about 50 ms of CPU at 640x480) is the host's work, and more than a frame period. So the pair is built
only when the pipeline has taken the previous frame, and then from the newest pair: no pair is matched only to
be dropped, and the matching of frame t+1 runs on one core while frame t is processed on the other."""

from __future__ import annotations

import threading

from ..types import Frame
from .slot import Captured, LatestSlot


class StereoBuildStage:
    """Takes raw pairs from ``raw`` (a source's slot) and puts built frames into :attr:`out`."""

    def __init__(self, builder, raw: LatestSlot, source: str) -> None:
        self.builder, self.raw, self.source = builder, raw, source
        self.out = LatestSlot()
        self.error: Exception | None = None
        self.built = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._guarded, name="twistcap-stereo-build", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _guarded(self) -> None:
        try:
            self._run()
        except Exception as exc:  # reported by the capture loop once it has saved what it has
            self.error = exc
        finally:
            self.out.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.out.wait_taken(timeout=0.1):
                continue  # the pipeline still has a frame waiting: a newer pair will do when it takes it
            item = self.raw.get(timeout=0.1)
            if item is None:
                if self.raw.closed:
                    return
                continue
            left, points, right = self.builder.build(*item.raw, self.source)
            self.built += 1
            self.out.put(Captured(Frame(item.index, item.time_s, left, points, right), item.captured_at, item.raw))

    def stop(self) -> None:
        self._stop.set()
        if self._thread.ident is not None:  # started (a capture may fail before it starts the stage)
            self._thread.join(timeout=5)
