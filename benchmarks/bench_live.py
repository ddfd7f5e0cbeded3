"""Live capture from `replay` at real time: frames dropped and latency (capture -> rows written), for the two-arm
RGB-D scene (640x480, 30 fps) and its stereo pair; `run` on the same recordings in the same process for context.

    python benchmarks/bench_live.py              # 180 frames each, 3 repeats
    python benchmarks/bench_live.py --repeats 1
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys

from _common import OUT, recording_rendered_apart, save, table


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--frames", type=int, default=180)
    args = p.parse_args()
    from twistcap import load_config, open_recording, run
    from twistcap.live import ReplaySource, capture

    rgbd = recording_rendered_apart("live-rgbd", frames=args.frames, **{"parametric.twist_hz": 0.6})
    stereo = recording_rendered_apart("live-stereo", frames=args.frames, stereo=True, **{"parametric.twist_hz": 0.6})
    # (recording, replay's preload): RGB-D replays decode into memory first by default, as a camera hands its
    # frames over decoded; decoded while playing, the PNG decoding shares the pipeline's cores.
    scenes = {"RGB-D": (rgbd, None), "RGB-D, decoded while playing": (rgbd, False), "stereo": (stereo, None)}
    results: dict[str, list[dict]] = {name: [] for name in scenes}
    for r in range(args.repeats):  # the scenes interleaved, so that the machine's load drifts over all of them
        for name, (path, preload) in scenes.items():
            config = load_config(path / "markers.toml")
            out = OUT / "runs" / f"live-{name.replace(', ', '-').replace(' ', '-')}-{r}"
            shutil.rmtree(out, ignore_errors=True)
            source = ReplaySource(open_recording(path, stereo=config.stereo), preload=preload)
            live = capture(source, config, out).session["live"]
            offline = run(open_recording(path, stereo=config.stereo), config).session["timing"]["frames_per_second"]
            results[name].append({**live, "run_fps": offline})
    rows = []
    for name, runs in results.items():
        rows.append((name, args.frames, f"{100 * statistics.median(x['dropped_fraction'] for x in runs):.1f} %",
                     f"{100 * max(x['dropped_fraction'] for x in runs):.1f} %",
                     f"{statistics.median(x['latency_ms']['median'] for x in runs):.0f}",
                     f"{statistics.median(x['latency_ms']['p95'] for x in runs):.0f}",
                     f"{statistics.median(x['achieved_fps'] for x in runs):.1f}",
                     f"{statistics.median(x['run_fps'] for x in runs):.1f}",
                     f"{statistics.median(x['source']['frames_late'] for x in runs):.0f}"))
    print(f"live from replay at 30 fps, median of {args.repeats} runs:")
    print(table(rows, ("scene", "frames", "dropped", "dropped worst", "latency median ms", "latency p95 ms",
                       "processed frames/s", "run frames/s (same process)",
                       "frames the replay itself delivered late")))
    save("live", results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
