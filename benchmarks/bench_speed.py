"""`twistcap run` speed against an earlier revision of twistcap, in the same run: the two are run alternately
in fresh processes on the same recording (PNG decoding included), and the ratio of their frames/s is the figure.

    python benchmarks/bench_speed.py                       # against 19668f8, the code when the issues were filed
    python benchmarks/bench_speed.py --baseline HEAD~3 --repeats 5
    python benchmarks/bench_speed.py --stereo              # the stereo pair of the same motion
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import ROOT, recording, save, table, worktree


def one_run(src: Path, rec: Path, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "PYTHONPATH": str(src)}
        out = Path(tmp) / "out"
        proc = subprocess.run([sys.executable, "-m", "twistcap.cli", "run", str(rec), "--config",
                               str(rec / "markers.toml"), "--out", str(out), *extra], env=env, capture_output=True,
                              text=True)
        if proc.returncode:
            raise SystemExit(f"run failed ({src}): {proc.stderr.strip().splitlines()[-1]}")
        return json.loads((out / "session.json").read_text())["timing"]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", default="19668f8", help="git revision to compare against (default 19668f8)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--stereo", action="store_true")
    p.add_argument("--frames", type=int, default=180)
    args = p.parse_args()
    overrides = {"frames": args.frames, "parametric.twist_hz": 0.6, **({"stereo": True} if args.stereo else {})}
    rec = recording("speed-stereo" if args.stereo else "speed-rgbd", **overrides)
    base = worktree(args.baseline)
    fps = {"current": [], "baseline": []}
    timing = {}
    for src in (ROOT / "src", base / "src"):  # compile each tree's kernels into its cache first (not timed)
        one_run(src, rec, ["--no-report"] if src == ROOT / "src" else [])
    for _ in range(args.repeats):
        t = one_run(ROOT / "src", rec, ["--no-report"])
        fps["current"].append(t["frames_per_second"])
        timing["current"] = t
        t = one_run(base / "src", rec, [])
        fps["baseline"].append(t["frames_per_second"])
        timing["baseline"] = t
    med = {k: statistics.median(v) for k, v in fps.items()}
    rows = [(name, " / ".join(f"{x:.1f}" for x in fps[name]), f"{med[name]:.1f}",
             ", ".join(f"{k} {v:.1f}" for k, v in timing[name]["ms_per_frame"].items()))
            for name in ("current", "baseline")]
    print(f"`twistcap run`, {'stereo' if args.stereo else 'RGB-D'} two-arm recording, {args.frames} frames "
          f"640x480, fresh process per run (kernels from the on-disk cache), interleaved:")
    print(table(rows, ("code", "frames/s per run", "median", "ms per frame (last run)")))
    # Runs next to each other share the machine's load, which moves by 2x over minutes here: the ratio of each
    # pair is the steadier figure.
    pairs = [c / b for c, b in zip(fps["current"], fps["baseline"])]
    print(f"\nratio current / baseline ({args.baseline}): median of the per-pair ratios "
          f"{statistics.median(pairs):.2f} (pairs {', '.join(f'{r:.2f}' for r in pairs)}); ratio of the medians "
          f"{med['current'] / med['baseline']:.2f}")
    save("speed" + ("-stereo" if args.stereo else ""), {"fps": fps, "ratio": med["current"] / med["baseline"],
                                                         "pair_ratios": pairs, "baseline": args.baseline,
                                                         "timing": timing})
    return 0


if __name__ == "__main__":
    sys.exit(main())
