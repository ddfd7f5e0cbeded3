"""Batch on Dask: eight 150-frame recordings on one worker and on two, in the same run; the scheduling overhead
per recording; each worker's memory over the batch.

    python benchmarks/bench_batch.py            # 8 recordings x 150 frames (rendered once, cached in bench_out/)
    python benchmarks/bench_batch.py --recordings 4 --frames 60
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import time
from collections import defaultdict

from _common import OUT, recording, save, table


def one_batch(paths, config, workers: int, tag: str) -> dict:
    from twistcap.batch import run_batch

    out = OUT / "runs" / f"batch-{tag}"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    report = run_batch(paths, config, out, workers=workers)
    wall = time.perf_counter() - t0
    done = [o for o in report.outcomes if o.status == "done"]
    if len(done) != len(paths):
        raise SystemExit(f"batch {tag}: {len(paths) - len(done)} recordings failed: {report.failed[0].error}")
    busy = sum(o.finished - o.started for o in done)
    first = min(o.started for o in done)
    last = max(o.finished for o in done)
    memory = defaultdict(list)
    for o in sorted(done, key=lambda o: o.finished):
        memory[o.worker].append(round(o.worker_rss_mb, 1))
    return {"workers": workers, "wall_s": wall, "tasks_busy_s": busy, "first_start_to_last_end_s": last - first,
            # What the cluster adds per recording beyond the work itself, with the workers already running.
            "overhead_per_recording_s": max(0.0, (last - first) - busy / workers) / len(done),
            "startup_s": wall - (last - first), "frames_per_second": [o.frames_per_second for o in done],
            "rss_mb_by_worker": dict(memory)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recordings", type=int, default=8)
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--repeats", type=int, default=1, help="pairs of (1 worker, 2 workers) batches, interleaved")
    args = p.parse_args()
    from twistcap import load_config

    paths = [recording(f"batch-{i}", frames=args.frames, seed=100 + i) for i in range(args.recordings)]
    config = load_config(paths[0] / "markers.toml")
    runs = []
    for r in range(args.repeats):
        for workers in (1, 2):
            runs.append(one_batch(paths, config, workers, f"{workers}w{r}"))
    one = statistics.median(x["wall_s"] for x in runs if x["workers"] == 1)
    two = statistics.median(x["wall_s"] for x in runs if x["workers"] == 2)
    rows = []
    for x in runs:
        growth = [m[-1] - m[0] for m in x["rss_mb_by_worker"].values()]
        rows.append((x["workers"], f"{x['wall_s']:.1f}", f"{x['startup_s']:.1f}",
                     f"{x['overhead_per_recording_s']:.3f}", f"{statistics.median(x['frames_per_second']):.1f}",
                     " / ".join(f"{m[0]:.0f}->{m[-1]:.0f}" for m in x["rss_mb_by_worker"].values()),
                     f"{max(growth):+.0f}"))
    print(f"batch of {args.recordings} recordings x {args.frames} frames (two-arm RGB-D 640x480), LocalCluster, one "
          f"thread per worker:")
    print(table(rows, ("workers", "wall s", "cluster start s", "overhead s/recording", "frames/s per recording",
                       "worker RSS MB first->last", "RSS growth MB")))
    print(f"\n2 workers vs 1 worker: {one / two:.2f}x faster ({one:.1f} s -> {two:.1f} s)")
    save("batch", {"runs": runs, "speedup_2_vs_1": one / two})
    return 0


if __name__ == "__main__":
    sys.exit(main())
