"""Load the compiled kernels before real-time work starts: the first call of each numba kernel reads it from
the on-disk cache (or compiles it, after an install), which takes a second or more that a live capture would
otherwise spend dropping its first frames."""

from __future__ import annotations

import tempfile
from pathlib import Path

_done: set[bool] = set()


def warm_up(stereo: bool = False) -> float:
    """Run the pipeline once over three frames of the built-in example (a stereo pair when ``stereo``) in a
    temporary folder. Returns the seconds it took; later calls return 0 at once."""
    if stereo in _done:
        return 0.0
    import time

    from .config import load_session_config
    from .io.open import open_recording
    from .pipeline import run
    from .synth import synthesize
    from .synth.config import load_synth_config

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="twistcap-warmup-") as tmp:
        path = Path(tmp) / "example"
        synthesize(path, load_synth_config(None, frames=3, stereo=stereo))
        run(open_recording(path), load_session_config(path / "markers.toml"))
    _done.add(stereo)
    return time.perf_counter() - t0
