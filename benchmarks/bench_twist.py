"""Twist accuracy over the conditions real cameras and arms have, several renders (seeds) each; `run` speed.

    python benchmarks/bench_twist.py                     # every condition, 3 seeds, then the speed runs
    python benchmarks/bench_twist.py --only shading --seeds 2 --jobs 2
    python benchmarks/bench_twist.py --set twist.fit_space=3d    # an alternative against the printed defaults
    python benchmarks/bench_twist.py --speed                 # the speed runs alone

Per condition and link: the gain (slope through the origin of estimated on true rate; mean and range over the
seeds), rate RMSE, direction over frames with |true rate| >= 1 deg/frame, the 1-s window error (median over
windows), the largest |twist| for the no-twist motion, marker RMSE. The default RGB-D sensor has depth noise
sigma_z = 0.0015 z^2 correlated over a 2-px Gaussian (window-matching sensors); the rows marked "independent
noise" keep the per-pixel noise of earlier versions.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from _common import OUT, SHARED, recording, save, table

MOCAP = SHARED / "mocap"
INDEPENDENT = {"sensor.depth_noise_correlation_px": 0.0}


def conditions() -> dict[str, dict]:
    """Condition name -> synth overrides (30 fps, both arms, forearm twist +-70 deg unless said otherwise)."""
    c = {
        "0.3 Hz": {"frames": 180, "parametric.twist_hz": 0.3},
        "0.6 Hz": {"frames": 180, "parametric.twist_hz": 0.6},
        "1.0 Hz": {"frames": 180, "parametric.twist_hz": 1.0},
        "no twist (3 s)": {"frames": 90, "parametric.twist_amplitude_deg": 0.0},
        "15 fps camera, 0.6 Hz": {"frames": 90, "fps": 15.0, "parametric.twist_hz": 0.6},  # up to 17.5 deg/frame
        "subject at 1.8 m": {"frames": 180, "parametric.twist_hz": 0.6, "parametric.distance_m": 1.8},
        "shading: ambient 0.3, faint sleeve": {"frames": 180, "parametric.twist_hz": 0.6, "lighting.ambient": 0.3,
                                               "sleeve_contrast": 0.3},
        "moving light, highlight": {"frames": 180, "parametric.twist_hz": 0.6, "lighting.moving_deg": 40.0,
                                    "lighting.specular": 0.3, "lighting.ambient": 0.4},
        "linear profile": {"frames": 180, "parametric.twist_hz": 0.6, "twist_profile": "linear"},
        "linear profile, round section": {"frames": 180, "parametric.twist_hz": 0.6, "twist_profile": "linear",
                                          "forearm_section": "round"},
        # the linear profile together with another condition (the figures of one condition at a time met
        # their targets on the default sleeve; these did not, docs/benchmarks.md)
        "linear profile + shading: ambient 0.3, faint sleeve": {"frames": 180, "parametric.twist_hz": 0.6,
                                                                "twist_profile": "linear", "lighting.ambient": 0.3,
                                                                "sleeve_contrast": 0.3},
        "linear profile + subject at 1.8 m": {"frames": 180, "parametric.twist_hz": 0.6, "twist_profile": "linear",
                                              "parametric.distance_m": 1.8},
        "linear profile + stereo": {"frames": 180, "parametric.twist_hz": 0.6, "twist_profile": "linear",
                                    "stereo": True},
        # most of the twist near the wrist: what the linear profile model cannot follow (docs/benchmarks.md)
        "quadratic profile": {"frames": 180, "parametric.twist_hz": 0.6, "twist_profile": "quadratic"},
        "coarse print (2.5 cm patches)": {"frames": 180, "parametric.twist_hz": 0.6, "sleeve_patch_m": 0.025},
        "fine print (5 mm patches)": {"frames": 180, "parametric.twist_hz": 0.6, "sleeve_patch_m": 0.005},
        "round section, 12 mm markers": {"frames": 180, "parametric.twist_hz": 0.6, "forearm_section": "round",
                                         "marker_radius_m": 0.012},
        "tapered forearm (0.4)": {"frames": 180, "parametric.twist_hz": 0.6, "forearm_taper": 0.4},
        "tapered forearm (0.4), subject at 1.8 m": {"frames": 180, "parametric.twist_hz": 0.6, "forearm_taper": 0.4,
                                                    "parametric.distance_m": 1.8},
        "stereo 0.6 Hz": {"frames": 180, "parametric.twist_hz": 0.6, "stereo": True},
        "stereo 1.0 Hz": {"frames": 180, "parametric.twist_hz": 1.0, "stereo": True},
        "stereo no twist (3 s)": {"frames": 90, "parametric.twist_amplitude_deg": 0.0, "stereo": True},
        "independent noise 0.6 Hz": {"frames": 180, "parametric.twist_hz": 0.6, **INDEPENDENT},
        "independent noise 1.0 Hz": {"frames": 180, "parametric.twist_hz": 1.0, **INDEPENDENT},
        "independent noise, no twist (3 s)": {"frames": 90, "parametric.twist_amplitude_deg": 0.0, **INDEPENDENT},
        "no depth noise 0.6 Hz": {"frames": 180, "parametric.twist_hz": 0.6, "sensor.depth_noise_k": 0.0},
        "linear profile, no depth noise": {"frames": 180, "parametric.twist_hz": 0.6, "twist_profile": "linear",
                                           "sensor.depth_noise_k": 0.0},  # the estimator's own bias on a profile
        "linear profile, round section, no depth noise": {"frames": 180, "parametric.twist_hz": 0.6,
                                                          "twist_profile": "linear", "forearm_section": "round",
                                                          "sensor.depth_noise_k": 0.0},
    }
    if MOCAP.exists():
        c["tennis serve (60 fps)"] = {"frames": 360, "fps": 60.0, "motion": "c3d", "c3d_start_s": 3.0,
                                      "motion_file": str(MOCAP / "kinematics_tennis_serve.c3d"),
                                      "c3d_azimuth_deg": -60.0, "c3d_distance_m": 1.5}  # from the serving side
        c["Qualisys walk (60 fps)"] = {"frames": 100, "fps": 60.0, "motion": "c3d", "c3d_distance_m": 1.3,
                                       "motion_file": str(MOCAP / "Qualisys.c3d")}
        c["Vicon walk (60 fps)"] = {"frames": 160, "fps": 60.0, "motion": "c3d", "c3d_distance_m": 1.3,
                                    "motion_file": str(MOCAP / "Movement_trial.c3d")}
        # real motion on a skin that turns from none at the elbow: a walk's twist is about as small as its noise
        c["linear profile + Qualisys walk"] = {**c["Qualisys walk (60 fps)"], "twist_profile": "linear"}
        c["linear profile + tennis serve"] = {**c["tennis serve (60 fps)"], "twist_profile": "linear"}
    return c


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name).strip("_").lower()


def run_one(task: tuple) -> dict:
    """Render (cached) and run one condition and seed; the scores. Runs in a worker process."""
    name, overrides, seed, settings, tag = task
    from twistcap import open_recording
    from twistcap.config import load_session_config
    from twistcap.evaluation import score_markers, score_twist
    from twistcap.pipeline import run
    from twistcap.synth import SynthTruth

    path = recording(f"twist-{_slug(name)}-seed{seed}", seed=seed, **overrides)
    config = load_session_config(path / "markers.toml", **settings)
    out = OUT / "runs" / f"{path.name}{tag}"
    result = run(open_recording(path, stereo=config.stereo), config, out)
    truth = SynthTruth(path)
    return {"condition": name, "seed": seed, "twist": score_twist(out, truth), "markers": score_markers(out, truth),
            "fps": result.session["timing"]["frames_per_second"]}


def summarize(runs: list[dict]) -> dict:
    """Per condition and link: means (and the gain's range) over the seeds."""
    out: dict = {}
    for r in runs:
        for link, t in r["twist"].items():
            out.setdefault(r["condition"], {}).setdefault(link, []).append(t)
        out[r["condition"]].setdefault("_markers", []).append(max(m["rmse_mm"] for m in r["markers"].values()))
    summary = {}
    for cond, links in out.items():
        summary[cond] = {"marker_rmse_mm_worst": max(links.pop("_markers"))}
        for link, ts in links.items():
            def mean(key):
                values = [t[key] for t in ts if np.isfinite(t[key])]
                return float(np.mean(values)) if values else float("nan")
            gains = [t["gain"] for t in ts]
            se = np.array([t.get("gain_stderr", float("nan")) for t in ts])
            # the mean gain's standard error from the frames' noise (the renders independent)
            gain_se = float(np.sqrt(np.nansum(se ** 2)) / np.isfinite(se).sum()) if np.isfinite(se).any() else np.nan
            summary[cond][link] = {"seeds": len(ts), "gain": mean("gain"), "gain_min": float(np.nanmin(gains)) if
                                   np.isfinite(gains).any() else float("nan"),
                                   "gain_max": float(np.nanmax(gains)) if np.isfinite(gains).any() else float("nan"),
                                   "gain_stderr": gain_se,
                                   "rate_rmse_deg": mean("rate_rmse_deg"),
                                   "rate_rmse_deg_worst": max(t["rate_rmse_deg"] for t in ts),
                                   "direction_accuracy": mean("direction_accuracy"),
                                   "window_error_median_deg": mean("window_error_median_deg"),
                                   "window_error_worst_deg": max((t["window_error_median_deg"] for t in ts
                                                                  if np.isfinite(t["window_error_median_deg"])),
                                                                 default=float("nan")),
                                   "max_abs_twist_deg": max(t["max_abs_twist_deg"] for t in ts),
                                   "estimated_fraction": mean("estimated_fraction"),
                                   "mean_abs_true_rate_deg": mean("mean_abs_true_rate_deg")}
    return summary


def print_summary(summary: dict) -> None:
    rows = []
    for cond, links in summary.items():
        for link, s in links.items():
            if link.startswith("marker"):
                continue
            no_twist = "no twist" in cond
            rows.append((cond, link, s["seeds"],
                         "-" if no_twist else f"{s['gain']:.3f} +- {s['gain_stderr']:.3f} ({s['gain_min']:.2f}-"
                                              f"{s['gain_max']:.2f})",
                         f"{s['rate_rmse_deg']:.2f} ({s['rate_rmse_deg_worst']:.2f})",
                         "-" if no_twist else f"{100 * s['direction_accuracy']:.1f} %",
                         f"{s['window_error_median_deg']:.1f} ({s['window_error_worst_deg']:.1f})",
                         f"{s['max_abs_twist_deg']:.1f}" if no_twist else "",
                         f"{links['marker_rmse_mm_worst']:.2f}", f"{100 * s['estimated_fraction']:.0f} %"))
    print(table(rows, ("condition", "link", "seeds", "gain mean +- SE (range)", "rate RMSE deg/frame mean (worst)",
                       "direction", "1-s window deg mean (worst)", "max abs twist deg", "marker RMSE mm worst",
                       "estimated")))


def speed(settings: dict, tag: str, repeats: int = 3) -> dict:
    """`run` on the 0.6 Hz recording (PNG decoding included), interleaved with the same run under the baseline
    settings (``--speed-baseline``, default: the defaults) in the same process: the ratio is the figure."""
    from twistcap import open_recording
    from twistcap.config import load_session_config
    from twistcap.pipeline import run

    path = recording("twist-0_6_hz-seed0", seed=0, **conditions()["0.6 Hz"])
    fps: dict[str, list] = {"measured": [], "baseline": []}
    timing = None
    for _ in range(repeats):
        for which, chosen in (("measured", settings), ("baseline", SPEED_BASELINE)):
            config = load_session_config(path / "markers.toml", **chosen)
            session = run(open_recording(path), config, OUT / "runs" / f"speed-{which}{tag}").session
            fps[which].append(session["timing"]["frames_per_second"])
            if which == "measured":
                timing = session["timing"]
    med = {k: statistics.median(v) for k, v in fps.items()}
    print(f"\nrun speed (0.6 Hz, 180 frames, PNG decoding included), median of {repeats} interleaved runs: "
          f"{med['measured']:.1f} frames/s, {med['measured'] / med['baseline']:.2f}x the baseline "
          f"{SPEED_BASELINE or 'defaults'} ({med['baseline']:.1f}); ms per frame in the last run: "
          + ", ".join(f"{k} {v:.2f}" for k, v in timing["ms_per_frame"].items()))
    return {"frames_per_second": fps, "ratio": med["measured"] / med["baseline"], "timing": timing}


def _settings(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


SPEED_BASELINE: dict = {}


def main() -> int:
    global SPEED_BASELINE
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", action="append", default=[], help="conditions whose name contains this (repeatable)")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config value for every run")
    p.add_argument("--speed", action="store_true", help="only the speed runs")
    p.add_argument("--no-speed", action="store_true", help="skip the speed runs")
    p.add_argument("--speed-baseline", action="append", default=[], metavar="KEY=VALUE",
                   help="settings of the speed baseline (default: the defaults)")
    args = p.parse_args()
    settings = _settings(args.set)
    SPEED_BASELINE = _settings(args.speed_baseline)
    tag = "".join(f"-{k}={v}" for k, v in settings.items())
    results: dict = {"settings": settings}
    if not args.speed:
        chosen = {k: v for k, v in conditions().items() if not args.only or any(o in k for o in args.only)}
        tasks = [(name, o, seed, settings, tag) for name, o in chosen.items() for seed in range(args.seeds)]
        if args.jobs > 1:
            with ProcessPoolExecutor(args.jobs) as pool:
                runs = list(pool.map(run_one, tasks))
        else:
            runs = [run_one(t) for t in tasks]
        results["runs"] = runs
        results["summary"] = summarize(runs)
        print_summary(results["summary"])
    if not args.no_speed and (args.speed or not args.only):
        results["speed"] = speed(settings, tag)
    save("twist" + tag + ("-" + "-".join(_slug(o) for o in args.only) if args.only else ""), results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
