"""Marker tracking: detection, identity, re-acquisition, 3D error and speed (issue: colour-marker capture).

    python benchmarks/bench_markers.py

Recordings: 640x480, 2 cm markers at 1.0-1.5 m, depth noise 0.0015 z^2, lighting +-30 %, R_WRIST hidden for
frames 100-109; and the crossing motion with the same three colours on both arms. Speed is measured in
one run on frames already decoded in memory, window tracker and full-frame baseline interleaved.
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import replace

import numpy as np

from _common import recording, save, table
from twistcap.config import load_session_config
from twistcap.io import open_recording
from twistcap.markers import FullFrameDetector, MarkerTracker
from twistcap.synth import SynthTruth

HIDE = (100, 110)


def score(path, config, cls=MarkerTracker):
    rec, truth = open_recording(path), SynthTruth(path)
    tracker = cls(config, rec.camera)
    obs = [tracker.update(f) for f in rec]
    pos = np.array([[o.position for o in fr] for fr in obs])
    tracked = np.array([[o.tracked for o in fr] for fr in obs])
    centres = truth.marker_centres
    visible = truth.marker_n_px >= 15
    d = np.linalg.norm(pos[:, :, None] - centres[:, None], axis=3)
    nearest = np.argmin(np.where(np.isnan(d), np.inf, d), axis=2)
    swaps = int(((nearest != np.arange(centres.shape[1])[None]) & tracked).sum())
    err = np.linalg.norm(pos - centres, axis=2)
    good = tracked & (nearest == np.arange(centres.shape[1])[None])
    return {
        "frames": len(obs), "detection_rate_visible": float(tracked[visible].mean()),
        "missed_visible": int((visible & ~tracked).sum()), "false_tracked_hidden": int((~visible & tracked &
                                                                                          (truth.marker_n_px == 0)).sum()),
        "identity_swaps": swaps, "rmse_mm": float(np.sqrt(np.mean(err[good] ** 2)) * 1000),
        "p95_mm": float(np.percentile(err[good], 95) * 1000), "max_mm": float(err[good].max() * 1000),
        "per_marker_rmse_mm": {n: float(np.sqrt(np.nanmean(err[good[:, k], k] ** 2)) * 1000)
                               for k, n in enumerate(truth.marker_names)},
    }, tracked, truth


def speed(path, config, n_frames=150, repeats=7):
    rec = open_recording(path)
    frames = list(rec.frames(0, n_frames))
    times = {"window": [], "full_frame": []}
    for _ in range(repeats):
        for name, cls in (("window", MarkerTracker), ("full_frame", FullFrameDetector)):
            tracker = cls(config, rec.camera)
            tracker.update(frames[0])  # first frame searches the whole image for both
            t0 = time.perf_counter()
            for f in frames[1:]:
                tracker.update(f)
            times[name].append((time.perf_counter() - t0) / (len(frames) - 1))
    w, f = statistics.median(times["window"]), statistics.median(times["full_frame"])
    return {"window_ms_per_frame": w * 1000, "full_frame_ms_per_frame": f * 1000, "speedup": f / w,
            "window_frames_per_s": 1.0 / w, "repeats": repeats, "frames": len(frames) - 1}


def speed_line(sp: dict) -> str:
    return (f"speed ({sp['frames']} frames in memory, median of {sp['repeats']} interleaved runs): window "
            f"{sp['window_ms_per_frame']:.3f} ms/frame ({sp['window_frames_per_s']:.0f} frames/s), full-frame "
            f"{sp['full_frame_ms_per_frame']:.3f} ms/frame -> {sp['speedup']:.1f}x")


def main() -> int:
    std = recording("markers-std", frames=300, hide=[{"marker": "R_WRIST", "start": HIDE[0], "stop": HIDE[1]}])
    cross = recording("markers-crossing", frames=300, motion="crossing", marker_palette="shared")
    config = load_session_config(std / "markers.toml")
    results = {}
    s, tracked, truth = score(std, config)
    k = truth.marker_names.index("R_WRIST")
    back = next(i for i in range(HIDE[1], len(tracked)) if truth.marker_n_px[i, k] >= 15)
    s["reacquired_after_frames"] = next(i for i in range(back, len(tracked)) if tracked[i, k]) - back
    results["standard"] = s
    results["standard_uncorrected_centroid"] = score(std, replace(config, marker_radius_m=None))[0]
    results["standard_full_frame_baseline"] = score(std, config, FullFrameDetector)[0]
    results["crossing_shared_colours"] = score(cross, load_session_config(cross / "markers.toml"))[0]
    results["crossing_full_frame_baseline"] = score(cross, load_session_config(cross / "markers.toml"),
                                                    FullFrameDetector)[0]
    results["speed"] = speed(std, config)
    save("markers", results)

    rows = []
    for name in ("standard", "standard_uncorrected_centroid", "standard_full_frame_baseline",
                 "crossing_shared_colours", "crossing_full_frame_baseline"):
        r = results[name]
        rows.append((name, f"{100 * r['detection_rate_visible']:.2f} %", r["identity_swaps"], f"{r['rmse_mm']:.2f}",
                     f"{r['p95_mm']:.2f}", f"{r['max_mm']:.1f}"))
    print(table(rows, ("recording / method", "detected (>=15 px visible)", "identity swaps", "RMSE mm", "p95 mm",
                       "max mm")))
    print(f"\nR_WRIST hidden frames {HIDE[0]}-{HIDE[1] - 1}: re-acquired {s['reacquired_after_frames']} frame(s) "
          f"after it reappears")
    print(speed_line(results["speed"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
