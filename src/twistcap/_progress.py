"""Progress bars on stderr (tqdm: rate and time left; silent when stderr is not a terminal)."""

from __future__ import annotations

import sys


class Progress:
    """A ``progress(done, total)`` callback for the library's long jobs, drawn by tqdm."""

    def __init__(self, label: str, total: int | None, *, enabled: bool | None = None, unit: str = "frame") -> None:
        from tqdm import tqdm

        tqdm.monitor_interval = 0  # no monitor thread: the frame decoders are forked from a single-threaded process

        self.bar = tqdm(total=total, desc=label, unit=unit, file=sys.stderr, dynamic_ncols=True,
                        disable=None if enabled is None else not enabled)

    def __call__(self, done: int, total: int | None = None) -> None:
        if total is not None and total != self.bar.total:
            self.bar.total = total
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self.bar.close()
