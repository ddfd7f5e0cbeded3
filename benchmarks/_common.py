"""Helpers shared by the benchmarks: cached synthetic recordings and result tables."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(os.environ.get("TWISTCAP_BENCH_OUT", ROOT / "bench_out"))
SHARED = Path(os.environ.get("TWISTCAP_SHARED_DATA", ROOT.parent / "shared" / "data"))


def recording(name: str, **overrides) -> Path:
    """A synthetic recording rendered once per distinct configuration (cached under bench_out/recordings; a new
    render of a name replaces the old one)."""
    from twistcap.synth.cache import cached_recording

    t0 = time.perf_counter()
    path = cached_recording(OUT / "recordings", name, one_per_name=True, **overrides)
    if time.perf_counter() - t0 > 1.0:
        print(f"  rendered {path.name} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return path


def recording_rendered_apart(name: str, **overrides) -> Path:
    """:func:`recording`, rendered (when not cached) in a child process: a process that has just rendered
    captured live at 21 instead of 33 frames/s in one measurement, so timing benchmarks keep rendering out."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(recording, name, **overrides).result()


def worktree(rev: str) -> Path:
    """A checkout of ``rev`` under bench_out/ (made once per revision)."""
    sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    path = OUT / "baseline-src" / sha
    if not (path / "src" / "twistcap").exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "worktree", "add", "--detach", "--force", str(path), sha], cwd=ROOT, check=True,
                       capture_output=True)
    return path


def save(name: str, results: dict) -> Path:
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{name}.json"
    path.write_text(json.dumps(results, indent=2, default=float) + "\n")
    return path


def table(rows: list[tuple], header: tuple) -> str:
    cols = list(zip(header, *rows))
    widths = [max(len(str(c)) for c in col) for col in cols]
    line = lambda r: "| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
    return "\n".join([line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|"] + [line(r) for r in rows])
