"""Stereo: calibration on real chessboard pairs, disparity accuracy on a real pair with ground truth against
OpenCV's block matcher, speed of disparity + points at 640x480, and the synthetic stereo path end to end.

    python benchmarks/bench_stereo.py
"""

from __future__ import annotations

import glob
import statistics
import sys
import time
from dataclasses import replace

import cv2
import numpy as np

from _common import OUT, SHARED, recording, save, table
from twistcap.calib.disparity import disparity, disparity_to_points, make_matcher
from twistcap.calib.stereo import calibrate_stereo, epipolar_errors, find_corners
from twistcap.config import StereoConfig, load_session_config
from twistcap.evaluation import score_markers, score_twist
from twistcap.io import open_recording
from twistcap.io.images import read_gray
from twistcap.pipeline import run, track
from twistcap.synth import SynthTruth


def calibration() -> dict:
    root = SHARED / "stereo" / "opencv_chessboards"
    left, right = sorted(glob.glob(str(root / "left*.jpg"))), sorted(glob.glob(str(root / "right*.jpg")))
    res = {}
    for label, limit in (("all pairs", 1e9), ("with view rejection (default)", 1.0)):
        calib = calibrate_stereo(left, right, (9, 6), 0.025, max_view_error_px=limit, log=lambda m: None)
        used = [(a, b) for a, b in zip(left, right) if a.split("/")[-1] in calib.views]
        epi = epipolar_errors(calib, [find_corners(read_gray(a), (9, 6)) for a, _ in used],
                              [find_corners(read_gray(b), (9, 6)) for _, b in used])
        res[label] = {"views": len(calib.views), "rejected": list(calib.rejected), "rms_px": calib.rms,
                      "epipolar_median_px": float(np.median(epi)), "epipolar_p90_px": float(np.percentile(epi, 90)),
                      "fx_left": float(calib.K1[0, 0]), "baseline_units": calib.baseline_m / 0.025}
    return res


def aloe() -> dict:
    root = SHARED / "stereo" / "aloe"
    L, R = read_gray(root / "aloeL.jpg"), read_gray(root / "aloeR.jpg")
    gt = cv2.imread(str(root / "aloeGT.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    known = gt > 0
    cfg = replace(StereoConfig(), min_disparity=0, num_disparities=224)
    ours = disparity(make_matcher(cfg), L, R)
    bm = cv2.StereoBM_create(numDisparities=224, blockSize=15)
    d_bm = bm.compute(L, R).astype(np.float32) / 16.0
    d_bm[d_bm < 0] = np.nan
    out = {}
    for name, d in (("twistcap SGBM (LR check, speckle filter)", ours), ("OpenCV StereoBM (block 15)", d_bm)):
        valid = known & np.isfinite(d)
        err = np.abs(d - gt)
        out[name] = {"coverage": float(valid.sum() / known.sum()),
                     "bad2_of_valid": float((err[valid] > 2).mean()),
                     "bad2_invalid_counted": float(((err > 2) | ~np.isfinite(d))[known].mean()),
                     "mae_px": float(err[valid].mean())}
    return out


def speed(repeats: int = 7) -> dict:
    path = recording("stereo-speed", frames=12, stereo=True)
    rec = open_recording(path)
    rec.read(0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(len(rec)):
            rec.read(i)
        times.append((time.perf_counter() - t0) / len(rec))
    cfg = rec.config
    return {"ms_per_frame": statistics.median(times) * 1000, "frames_per_second": 1 / statistics.median(times),
            "includes": "PNG decoding of both images, rectification, SGBM, reprojectImageTo3D",
            "parameters": {"mode": cfg.mode, "num_disparities": cfg.num_disparities, "min_disparity": cfg.min_disparity,
                           "block_size": cfg.block_size, "disp12_max_diff": cfg.disp12_max_diff,
                           "speckle_window_size": cfg.speckle_window_size}}


MOTIONS = {  # the subject at 1.45 m puts the forearms at 1.1-1.3 m, the 1.2 m
    "0.6 Hz twist": {"frames": 120, "parametric.twist_hz": 0.6, "parametric.distance_m": 1.45},
    "1.0 Hz twist": {"frames": 120, "parametric.twist_hz": 1.0, "parametric.distance_m": 1.45},
    "0.3 Hz twist": {"frames": 120, "parametric.twist_hz": 0.3, "parametric.distance_m": 1.45},
    "no twist (3 s)": {"frames": 90, "parametric.twist_amplitude_deg": 0.0, "parametric.distance_m": 1.45},
}
def synthetic() -> dict:
    """Each motion rendered as RGB-D (the default sensor: depth noise correlated over ~2 px, as a window-matching
    sensor's) and as stereo (B = 0.12 m); markers by ``track`` on the first motion, twist by ``run`` (each sensor
    with its own defaults) on all."""
    res = {}
    for k, (motion_name, motion) in enumerate(MOTIONS.items()):
        suffix = "" if k == 0 else "-" + motion_name.split(" ")[0]
        rgbd = recording("stereo-vs-rgbd-rgbd" + suffix, **motion)
        stereo = recording("stereo-vs-rgbd-stereo" + suffix, stereo=True, baseline_m=0.12, **motion)
        for name, path in (("RGB-D", rgbd), ("stereo B=0.12 m", stereo)):
            config = load_session_config(path / "markers.toml")
            truth = SynthTruth(path)
            entry = res.setdefault(motion_name, {}).setdefault(name, {})
            if k == 0:
                out_t = OUT / "runs" / f"{path.name}-track"
                track(open_recording(path, stereo=config.stereo), config, out_t)
                entry["markers"] = score_markers(out_t, truth)
            out_r = OUT / "runs" / f"{path.name}-run"
            run(open_recording(path, stereo=config.stereo), config, out_r)
            entry["twist"] = score_twist(out_r, truth)
    return res


def main() -> int:
    results = {}
    if (SHARED / "stereo").exists():
        results["calibration"] = calibration()
        results["aloe"] = aloe()
    results["speed"] = speed()
    results["synthetic"] = synthetic()
    save("stereo", results)
    if "calibration" in results:
        print(table([(k, v["views"], ", ".join(v["rejected"]) or "-", f"{v['rms_px']:.3f}",
                      f"{v['epipolar_median_px']:.3f}", f"{v['epipolar_p90_px']:.3f}")
                     for k, v in results["calibration"].items()],
                    ("opencv chessboards (9x6)", "pairs used", "rejected", "RMS px", "epipolar median px",
                     "epipolar p90 px")))
        print()
        print(table([(k, f"{100 * v['coverage']:.1f} %", f"{100 * v['bad2_of_valid']:.1f} %",
                      f"{100 * v['bad2_invalid_counted']:.1f} %", f"{v['mae_px']:.2f}")
                     for k, v in results["aloe"].items()],
                    ("Middlebury aloe (full size)", "coverage", "bad >2 px (valid)", "bad >2 px (invalid = bad)",
                     "MAE px (valid)")))
    sp = results["speed"]
    print(f"\ndisparity + points at 640x480: {sp['ms_per_frame']:.1f} ms/frame = {sp['frames_per_second']:.1f} "
          f"frames/s ({sp['includes']}; {sp['parameters']})")
    first = next(iter(results["synthetic"].values()))
    print()
    print(table([(name, f"{max(m['rmse_mm'] for m in r['markers'].values()):.2f}") for name, r in first.items()],
                ("synthetic, forearms at 1.1-1.3 m", "worst marker RMSE mm (track)")))
    rows = []
    for motion_name, by_sensor in results["synthetic"].items():
        ref = by_sensor["RGB-D"]["twist"]
        for name, r in by_sensor.items():
            for link, t in r["twist"].items():
                ratio = t["rate_rmse_deg"] / ref[link]["rate_rmse_deg"]
                rows.append((motion_name, name, link, f"{100 * t['direction_accuracy']:.1f} %"
                             if t["frames_true_rate_ge_1"] else "-", f"{t['rate_rmse_deg']:.2f}",
                             f"{ratio:.2f}x", f"{t['window_error_median_deg']:.1f}",
                             f"{t['max_abs_twist_deg']:.1f}" if motion_name.startswith("no twist") else "-"))
    print()
    print(table(rows, ("motion", "sensor", "link", "direction ok", "rate RMSE deg/frame", "vs RGB-D",
                       "1-s window error deg", "max |twist| deg")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
