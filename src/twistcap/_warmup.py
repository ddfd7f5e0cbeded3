"""Load the compiled kernels before real-time work starts: the first call of each numba kernel reads it from
the on-disk cache (or compiles it, after an install), which takes a second or more that a live capture would
otherwise spend dropping its first frames."""

from __future__ import annotations

import tempfile
from pathlib import Path

_done: set[bool] = set()


def warm_up(stereo: bool = False) -> float:
    """Run the pipeline once over three frames of the built-in example (a stereo pair when ``stereo``),
    without writing outputs. Returns the seconds it took; later calls return 0 at once."""
    if stereo in _done:
        return 0.0
    import time

    from .config import load_session_config
    from .errors import InputError
    from .io.open import open_recording
    from .pipeline import run
    from .synth import synthesize
    from .synth.cache import cached_recording
    from .synth.config import load_synth_config

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="twistcap-warmup-") as tmp:
        try:  # rendered once into the user's cache: rendering takes longer than the run itself
            path = cached_recording(user_cache() / "warmup", "example", frames=3, stereo=stereo)
        except (OSError, InputError):  # no writable cache folder: render here
            path = Path(tmp) / "example"
            synthesize(path, load_synth_config(None, frames=3, stereo=stereo))
        run(open_recording(path), load_session_config(path / "markers.toml"))
    # Imported by the writers at the first row of palm.csv (its quaternions): 60-110 ms that a live capture's
    # first frame would otherwise wait.
    import scipy.spatial.transform  # noqa: F401
    _done.add(stereo)
    return time.perf_counter() - t0


def user_cache() -> Path:
    """twistcap's folder in the user's cache ($XDG_CACHE_HOME, else ~/.cache)."""
    import os

    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "twistcap"


KERNEL_MODULES = ("flow/_hch_kernels.py", "flow/_lk_kernels.py", "flow/_surface_kernels.py",
                  "flow/_coherence_kernels.py", "markers/_kernels.py", "twist/_kernels.py")


def kernels_cached() -> bool:
    """Whether numba's on-disk cache holds the kernels of every kernel module (beside the sources, or under
    NUMBA_CACHE_DIR). False after a fresh install: the first run would spend its first frames compiling."""
    import os

    root = Path(__file__).parent
    cache_dir = os.environ.get("NUMBA_CACHE_DIR")
    for module in KERNEL_MODULES:
        source = root / module
        places = [source.parent / "__pycache__"]
        if cache_dir:
            places.append(Path(cache_dir))
        if not any(any(p.rglob(f"{source.stem}.*.nbi")) for p in places if p.exists()):
            return False
    return True


def compile_if_needed(say=print) -> float:
    """After a fresh install: compile the kernels now, with a message, so that the job's own rate is the steady
    one. Returns the seconds spent (0 when the cache was there)."""
    if kernels_cached():
        return 0.0
    say("twistcap: compiling the numba kernels (once after installing; about a minute)...")
    seconds = warm_up()
    say(f"twistcap: kernels compiled in {seconds:.0f} s and cached")
    return seconds
