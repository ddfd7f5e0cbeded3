"""Invisible markers: 3D flow accuracy of HCH against the DIS baseline, synthetic and real, and speed.

    python benchmarks/bench_flow.py

Synthetic: forearms twisting at peak rates of 30, 90 and 180 deg/s while the arms move (640x480, 1.0-1.5 m,
depth noise 0.0015 z^2, lighting +-30 %); invisible markers sampled on the forearm sleeves; the search is
centred on the point moved by the link's rigid motion from the tracked markers (no twist prediction).
Real: ICL-NUIM living room pairs with ground-truth poses, and TUM fr2 desk frames warped by known rigid
motions (including rotations about axes lying in the scene). Endpoint error (EPE) is |estimated 3D flow -
true 3D flow| of each accepted flow; both methods are scored on the same sampled points in the same run.
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import replace

import numpy as np

from _common import SHARED, recording, save, table
from twistcap import CameraModel, Frame
from twistcap.calib import depth_to_points
from twistcap.config import FlowConfig, load_session_config
from twistcap.flow import dis_flow, hch_flow, prepare_frame, sample_markers
from twistcap.io import open_recording, read_color, read_depth
from twistcap.io.trajectory import read_trajectory_log
from twistcap.markers import MarkerTracker
from twistcap.synth import SynthTruth, rotation_about, warp_frame
from twistcap.twist.link import link_motion

RATES = (30, 90, 180)  # peak twist rate, deg/s; amplitude 70 deg


def _stats(epe: np.ndarray, accepted: int, sampled: int) -> dict:
    epe = np.asarray(epe)
    return {"sampled": int(sampled), "accepted": int(accepted), "accepted_fraction": accepted / max(sampled, 1),
            "median_mm": float(np.median(epe) * 1000) if len(epe) else None,
            "p90_mm": float(np.percentile(epe, 90) * 1000) if len(epe) else None,
            "within_3mm": float((epe < 0.003).mean()) if len(epe) else None}


def synthetic(rate: int) -> dict:
    hz = rate / (2 * np.pi * 70.0)
    path = recording(f"flow-twist{rate}", frames=60, **{"parametric.twist_hz": hz})
    rec, truth = open_recording(path), SynthTruth(path)
    session = load_session_config(path / "markers.toml")
    tracker = MarkerTracker(session, rec.camera)
    config = FlowConfig()
    names = truth.marker_names
    out = {"hch": {"epe": [], "acc": 0, "n": 0, "per_forearm": []}, "dis": {"epe": [], "acc": 0, "n": 0}}
    prev = prev_obs = None
    for t, frame in enumerate(rec):
        obs = {o.name: o for o in tracker.update(frame)}
        if prev is not None and t % 2 == 0:
            labels = truth.labels(t - 1)
            for side in "RL":
                mask = labels == truth.primitive_names.index(f"{side}_forearm") + 1
                e, w = f"{side}_ELBOW", f"{side}_WRIST"
                if not all(o[n].tracked for o in (obs, prev_obs) for n in (e, w)):
                    continue
                T = link_motion(prev_obs[e].position, prev_obs[w].position, obs[e].position, obs[w].position)
                ffa = prepare_frame(prev, rec.camera, config.hch)
                ffb = prepare_frame(frame, rec.camera, config.hch)
                px = sample_markers(ffa, mask, config)
                start_true, end_true = truth.flow(t - 1, t, px, rec.camera)
                true_flow = end_true - start_true
                flow = hch_flow(ffa, ffb, px, rec.camera, config, predicted=start_true @ T[:3, :3].T + T[:3, 3])
                epe = np.linalg.norm(flow.vectors - true_flow, axis=1)[flow.valid]
                out["hch"]["epe"].append(epe)
                out["hch"]["acc"] += int(flow.valid.sum())
                out["hch"]["n"] += len(px)
                out["hch"]["per_forearm"].append(int(flow.valid.sum()))
                d = dis_flow(prev, frame, px)
                out["dis"]["epe"].append(np.linalg.norm(d.vectors - true_flow, axis=1)[d.valid])
                out["dis"]["acc"] += int(d.valid.sum())
                out["dis"]["n"] += len(px)
        prev, prev_obs = frame, obs
    res = {m: _stats(np.concatenate(out[m]["epe"]), out[m]["acc"], out[m]["n"]) for m in ("hch", "dis")}
    res["hch"]["min_accepted_per_forearm"] = int(min(out["hch"]["per_forearm"]))
    res["hch"]["median_accepted_per_forearm"] = float(np.median(out["hch"]["per_forearm"]))
    res["true_rate_deg_per_s"] = rate
    return res


REAL_CONFIG = replace(FlowConfig(), search_radius_m=0.045, max_markers=600, spacing_px=8,
                      hch=replace(FlowConfig().hch, radius_m=0.03))


def _score_pair(fa: Frame, fb: Frame, camera: CameraModel, T: np.ndarray) -> dict:
    """HCH and DIS on one pair whose true motion is the rigid ``T`` (frame a -> frame b camera coordinates)."""
    config = REAL_CONFIG
    ffa, ffb = prepare_frame(fa, camera, config.hch), prepare_frame(fb, camera, config.hch)
    mask = np.zeros(fa.points.shape[:2], bool)
    mask[20:-20, 20:-20] = True
    px = sample_markers(ffa, mask, config)
    res = {}
    for name, flow in (("hch", hch_flow(ffa, ffb, px, camera, config)), ("dis", dis_flow(fa, fb, px))):
        true = flow.start @ T[:3, :3].T + T[:3, 3] - flow.start
        epe = np.linalg.norm(flow.vectors - true, axis=1)[flow.valid]
        res[name] = (epe, int(flow.valid.sum()), len(px))
    return res


def real_pairs() -> dict:
    results = {}
    icl = SHARED / "rgbd" / "icl_nuim_livingroom1"
    if icl.exists():
        cam = CameraModel(640, 480, 525.0, 525.0, 319.5, 239.5, depth_scale=1000.0)
        poses = read_trajectory_log(icl / "trajectory.log")

        def frame(i):
            return Frame(i, 0.0, read_color(icl / "color" / f"{i:05d}.jpg"),
                         depth_to_points(read_depth(icl / "depth" / f"{i:05d}.png"), cam))
        for a, b in ((0, 1), (1, 2), (2, 3), (3, 4), (0, 2)):
            results[f"icl {a}-{b}"] = _score_pair(frame(a), frame(b), cam, np.linalg.inv(poses[b]) @ poses[a])
    tum = SHARED / "rgbd" / "tum_fr2_desk"
    if tum.exists():
        cam = CameraModel(640, 480, 520.9, 521.0, 325.1, 249.7, depth_scale=5000.0)
        for name in ("1", "2"):
            f = Frame(0, 0.0, read_color(tum / f"{name}.png"), depth_to_points(read_depth(tum / f"{name}_depth.png"), cam))
            centre = f.points[240, 320].astype(float)
            if not np.isfinite(centre).all():
                centre = np.array([0.0, 0.0, float(np.nanmedian(f.points[..., 2]))])
            low = f.points[400, 320].astype(float)
            if not np.isfinite(low).all():
                low = centre
            from twistcap.geometry import axis_angle_matrix, rigid

            motions = {
                "6-DoF 1.5 cm, 1 deg": rigid(axis_angle_matrix(np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2]),
                                                                np.radians(1.0)), np.array([0.012, -0.006, 0.006])),
                "2 deg about a vertical axis in the scene": rotation_about(np.array([0.0, 1.0, 0.0]), centre, np.radians(2.0)),
                "2 deg about a horizontal axis on the desk": rotation_about(np.array([1.0, 0.0, 0.0]), low, np.radians(2.0)),
            }
            for label, T in motions.items():
                results[f"tum {name}: {label}"] = _score_pair(f, warp_frame(f, cam, T), cam, T)
    return results


def speed(repeats: int = 9) -> dict:
    path = recording("flow-twist90", frames=60, **{"parametric.twist_hz": 90 / (2 * np.pi * 70.0)})
    rec, truth = open_recording(path), SynthTruth(path)
    config = replace(FlowConfig(), max_markers=300)
    fa, fb = rec.read(20), rec.read(21)
    labels = truth.labels(20)
    mask = np.isin(labels, [truth.primitive_names.index(f"{s}_forearm") + 1 for s in "RL"])
    vs, us = np.nonzero(mask)
    m = 16
    roi = (max(0, us.min() - m), us.max() + m, max(0, vs.min() - m), vs.max() + m)
    px = sample_markers(prepare_frame(fa, rec.camera, config.hch, roi), mask, config)
    start, end = truth.flow(20, 21, px, rec.camera)
    pred = start + (end - start) * 0.5  # a prediction that is half right
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ffa = prepare_frame(fa, rec.camera, config.hch, roi)
        ffb = prepare_frame(fb, rec.camera, config.hch, roi)
        t1 = time.perf_counter()
        hch_flow(ffa, ffb, px, rec.camera, config, predicted=pred)
        t2 = time.perf_counter()
        times.append((t1 - t0, t2 - t1))
    prep = statistics.median(t[0] for t in times) / 2  # each frame is prepared once in a stream
    match = statistics.median(t[1] for t in times)
    return {"markers": len(px), "prepare_ms_per_frame": prep * 1000, "describe_and_match_ms": match * 1000,
            "total_ms_per_pair": (prep + match) * 1000, "repeats": repeats}


def main() -> int:
    results = {"synthetic": {r: synthetic(r) for r in RATES}, "speed": speed()}
    real = real_pairs()
    results["real"] = {k: {m: _stats(*v[m]) for m in ("hch", "dis")} for k, v in real.items()}
    save("flow", results)
    rows = []
    for r, res in results["synthetic"].items():
        for m in ("hch", "dis"):
            s = res[m]
            rows.append((f"synthetic {r} deg/s", m.upper(), f"{100 * s['accepted_fraction']:.0f} %", f"{s['median_mm']:.2f}",
                         f"{s['p90_mm']:.2f}", f"{100 * s['within_3mm']:.1f} %"))
    for k, v in results["real"].items():
        for m in ("hch", "dis"):
            s = v[m]
            rows.append((k, m.upper(), f"{100 * s['accepted_fraction']:.0f} %", f"{s['median_mm']:.2f}",
                         f"{s['p90_mm']:.2f}", f"{100 * s['within_3mm']:.1f} %"))
    print(table(rows, ("pair set", "method", "accepted", "median EPE mm", "p90 mm", "within 3 mm")))
    for r, res in results["synthetic"].items():
        print(f"synthetic {r} deg/s: accepted HCH flows per forearm per frame: median "
              f"{res['hch']['median_accepted_per_forearm']:.0f}, minimum {res['hch']['min_accepted_per_forearm']}")
    sp = results["speed"]
    print(f"speed: {sp['markers']} markers, describe + match {sp['describe_and_match_ms']:.2f} ms, colour planes "
          f"{sp['prepare_ms_per_frame']:.2f} ms per frame -> {sp['total_ms_per_pair']:.2f} ms per frame pair "
          f"(median of {sp['repeats']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
