"""Per-stage wall-clock accounting for session.json."""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator


class StageTimer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

    def report(self, frames: int) -> dict:
        total = sum(self.seconds.values())
        return {
            "seconds": {k: round(v, 4) for k, v in self.seconds.items()},
            "ms_per_frame": {k: round(1000 * v / max(frames, 1), 3) for k, v in self.seconds.items()},
            "total_seconds": round(total, 4),
            "frames_per_second": round(frames / total, 2) if total > 0 else None,
        }
