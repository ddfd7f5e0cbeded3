"""Wall time of the test suite against an earlier revision's suite, in the same run: the two alternate, each run
as its Makefile's `test` target runs it (the current one on every core, `-n auto --dist worksteal`), with the
same ../shared/data, and the ratio of each pair is the figure.

    python benchmarks/bench_suite.py                  # against 19668f8, the code when the issues were filed
    python benchmarks/bench_suite.py --repeats 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from _common import ROOT, SHARED, save, table, worktree


def one_suite(src: Path, args: list[str], bytecode: bool) -> tuple[float, str]:
    """(wall seconds, pytest's last line) of one run of the suite in checkout ``src``; ``bytecode``: with
    bytecode caching on whatever the environment says (the current Makefile's `test` does that)."""
    env = {**os.environ, "PYTHONPATH": str(src / "src"), "TWISTCAP_SHARED_DATA": str(SHARED)}
    if bytecode:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", *args], cwd=src,
                          env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    last = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr.strip()[-200:]
    if proc.returncode:
        failed = [line for line in proc.stdout.splitlines() if line.startswith(("FAILED", "ERROR"))]
        raise SystemExit(f"the suite failed in {src}: {last}\n" + "\n".join(failed))
    return wall, last


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", default="19668f8", help="git revision to compare against (default 19668f8)")
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    base = worktree(args.baseline)
    suites = {"current": (ROOT, ["-n", "auto", "--dist", "worksteal"], True), "baseline": (base, [], False)}
    for suite in suites.values():  # kernels compiled and scenes rendered into each tree's caches (not timed)
        one_suite(*suite)
    walls: dict[str, list[float]] = {name: [] for name in suites}
    lines = {}
    for _ in range(args.repeats):
        for name, suite in suites.items():
            wall, lines[name] = one_suite(*suite)
            walls[name].append(wall)
    rows = [(name, " / ".join(f"{w:.1f}" for w in walls[name]), f"{statistics.median(walls[name]):.1f}", lines[name])
            for name in suites]
    print("test suite wall time, alternating, same machine and ../shared/data:")
    print(table(rows, ("suite", "wall s per run", "median", "pytest (last run)")))
    pairs = [c / b for c, b in zip(walls["current"], walls["baseline"])]
    print(f"\nratio current / baseline ({args.baseline}): median of the per-pair ratios {statistics.median(pairs):.2f} "
          f"(pairs {', '.join(f'{r:.2f}' for r in pairs)})")
    save("suite", {"walls": walls, "pairs": pairs})
    return 0


if __name__ == "__main__":
    sys.exit(main())
