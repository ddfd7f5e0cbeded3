"""Twist: the measured angle and the paper's vote on synthetic arms and on arms driven by real motion capture;
speed of the whole `twistcap run`.

    python benchmarks/bench_twist.py [--quick] [--set twist.fit_space=joint ...]

``--set KEY=VALUE`` (repeatable) changes a configuration value in every run, to measure an alternative against
the printed defaults; its runs and results go to names tagged with the settings.

Synthetic: both arms, forearm twist +-70 deg at 0.3, 0.6 and 1.0 Hz while shoulders and elbows move, 30 fps,
noise as in the marker benchmark (depth 0.0015 z^2, lighting +-30 %). Real motion: the tennis serve (OptiTrack),
a Qualisys walk and a Vicon walk from ../shared/data/mocap, rendered at 60 fps. Also: an arm that swings and
bends without twisting (3 s), and a plain sleeve (shape cues only).
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from _common import OUT, SHARED, recording, save, table
from twistcap.config import load_session_config
from twistcap.evaluation import score_markers, score_twist
from twistcap.io import open_recording
from twistcap.pipeline import run
from twistcap.synth import SynthTruth

MOCAP = SHARED / "mocap"


def scenes(quick: bool) -> dict[str, dict]:
    n = 90 if quick else 180
    s = {
        "twist 0.3 Hz": dict(frames=n, **{"parametric.twist_hz": 0.3}),
        "twist 0.6 Hz": dict(frames=n, **{"parametric.twist_hz": 0.6}),
        "twist 1.0 Hz": dict(frames=n, **{"parametric.twist_hz": 1.0}),
        "no twist (3 s)": dict(frames=90, **{"parametric.twist_amplitude_deg": 0.0}),
        "plain sleeve 0.6 Hz": dict(frames=n, sleeve="plain", **{"parametric.twist_hz": 0.6}),
    }
    if MOCAP.exists():
        s["tennis serve (60 fps)"] = dict(frames=180 if quick else 360, fps=60.0, motion="c3d",
                                          motion_file=str(MOCAP / "kinematics_tennis_serve.c3d"), c3d_start_s=3.0,
                                          c3d_azimuth_deg=-60.0, c3d_distance_m=1.5)  # from the serving side
        s["Qualisys walk (60 fps)"] = dict(frames=100, fps=60.0, motion="c3d", motion_file=str(MOCAP / "Qualisys.c3d"),
                                           c3d_distance_m=1.3)
        s["Vicon walk (60 fps)"] = dict(frames=160, fps=60.0, motion="c3d",
                                        motion_file=str(MOCAP / "Movement_trial.c3d"), c3d_distance_m=1.3)
    return s


def _settings(argv: list[str]) -> dict:
    """``--set KEY=VALUE`` pairs (VALUE read as JSON when it parses, else as text)."""
    out = {}
    for flag, item in zip(argv, argv[1:]):
        if flag == "--set":
            key, _, value = item.partition("=")
            try:
                out[key] = json.loads(value)
            except json.JSONDecodeError:
                out[key] = value
    return out


SETTINGS = _settings(sys.argv)
TAG = "".join(f"-{k}={v}" for k, v in SETTINGS.items())


def run_one(name: str, path: Path, method: str, extra: dict | None = None, *, settings: bool = True) -> dict:
    chosen = SETTINGS if settings else {}
    config = load_session_config(path / "markers.toml", **{"twist.method": method, **chosen, **(extra or {})})
    out = OUT / "runs" / f"{path.name}-{method}{TAG if settings else ''}"
    session = run(open_recording(path), config, out).session
    truth = SynthTruth(path)
    return {"twist": score_twist(out, truth), "markers": score_markers(out, truth), "session": session}


def main() -> int:
    quick = "--quick" in sys.argv
    results = {}
    for name, overrides in scenes(quick).items():
        path = recording("twist-" + name.split(" (")[0].replace(" ", "_").replace(".", ""), **overrides)
        results[name] = {m: run_one(name, path, m) for m in ("fit", "vote")}
        if name.startswith("plain"):
            results[name]["fit-parabola"] = run_one(name, path, "fit", {"flow.refine": "parabola",
                                                                       "flow.shape_weight": 1.0})
    summary = {}
    rows = []
    for name, by_method in results.items():
        for method, res in by_method.items():
            for link, t in res["twist"].items():
                summary.setdefault(name, {}).setdefault(method, {})[link] = t
                rows.append((name, method, link, f"{100 * t['direction_accuracy']:.1f} %" if t["frames_true_rate_ge_1"]
                             else "-", f"{t['rate_rmse_deg']:.2f}", f"{t['mean_abs_true_rate_deg']:.2f}",
                             f"{t['window_error_median_deg']:.1f}", f"{t['max_abs_twist_deg']:.1f}" if
                             name.startswith("no twist") else "", f"{100 * t['estimated_fraction']:.0f} %"))
    print(table(rows, ("recording", "method", "link", "direction ok (|true|>=1)", "rate RMSE deg/frame",
                       "mean |true| deg/frame", "1-s window error median deg", "max |twist| deg",
                       "estimated")))
    # The no-twist figure on other renders of the same motion (textures and noise from other seeds).
    drift = {}
    for seed in (1, 2, 3, 4):
        path = recording(f"twist-no_twist-seed{seed}", **scenes(quick)["no twist (3 s)"], seed=seed)
        res = run_one(f"no twist seed {seed}", path, "fit")["twist"]
        drift[seed] = {link: t["max_abs_twist_deg"] for link, t in res.items()}
    print("\nno twist (3 s), other seeds: max |twist| deg " + "; ".join(
        f"seed {seed} " + " / ".join(f"{v:.1f}" for v in d.values()) for seed, d in drift.items()))
    summary["no twist (3 s), other seeds"] = drift
    # The tennis serve on other renders (the fit): its figures sit close to the 0.5 deg/frame limit.
    if "tennis serve (60 fps)" in scenes(quick):
        serve = {}
        for seed in (1, 2):
            path = recording(f"twist-tennis_serve-seed{seed}", **scenes(quick)["tennis serve (60 fps)"], seed=seed)
            res = run_one(f"tennis serve seed {seed}", path, "fit")["twist"]
            serve[seed] = {link: {"rate_rmse_deg": t["rate_rmse_deg"], "direction_accuracy": t["direction_accuracy"],
                                  "estimated_fraction": t["estimated_fraction"]} for link, t in res.items()}
        print("tennis serve (60 fps), other seeds: rate RMSE deg/frame (direction) " + "; ".join(
            f"seed {seed} " + " / ".join(f"{v['rate_rmse_deg']:.2f} ({100 * v['direction_accuracy']:.0f} %)"
                                         for v in d.values()) for seed, d in serve.items()))
        summary["tennis serve (60 fps), other seeds"] = serve
    # Speed of the whole run (decoding included) on the 0.6 Hz recording, fit method, interleaved with the
    # session-2 configuration (OpenCV's backward check, frame-gap averaging) as the same-run baseline.
    path = recording("twist-twist_06_Hz", **scenes(quick)["twist 0.6 Hz"])
    # With --set, the baseline is the defaults instead.
    measured = "defaults" if not SETTINGS else "with" + TAG.replace("-", " ")
    base_name, base_extra = ("session-2 configuration", {"twist.keyframe_max_deg": 0, "twist.frame_gap": 2,
                                                         "flow.lk_back_check": "pyramid"}) if not SETTINGS else ("defaults", {})
    fps, sessions = {measured: [], base_name: []}, []
    for _ in range(3):
        for name, extra, own in ((measured, {}, True), (base_name, base_extra, False)):
            sess = run_one("twist 0.6 Hz", path, "fit", extra, settings=own)["session"]
            fps[name].append(sess["timing"]["frames_per_second"])
            if name == measured:
                sessions.append(sess)
    sess = sorted(sessions, key=lambda x: x["timing"]["frames_per_second"])[1]  # the median run
    timing = sess["timing"]
    med = {k: statistics.median(v) for k, v in fps.items()}
    print(f"\nrun speed (twist 0.6 Hz, {sess['frames_processed']} frames, fit, decoding in a reader thread), median "
          f"of 3 interleaved runs: {measured} {med[measured]:.1f} frames/s, {med[measured] / med[base_name]:.2f}x "
          f"the {base_name} ({med[base_name]:.1f}); ms per frame in the median run: "
          + ", ".join(f"{k} {v:.2f}" for k, v in timing["ms_per_frame"].items())
          + f"; decoding itself {1000 * timing['decode_seconds_in_reader_thread'] / sess['frames_processed']:.2f} "
          f"ms per frame in the reader thread")
    save("twist" + TAG, {"summary": summary, "speed": timing, "speed_runs_fps": fps, "settings": SETTINGS})
    return 0


if __name__ == "__main__":
    sys.exit(main())
