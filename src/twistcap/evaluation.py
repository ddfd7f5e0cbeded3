"""``twistcap eval``: score a run against the ground truth of a synthetic recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError
from .io.results import read_markers_csv, read_twist_csv


def score_markers(out: Path, truth) -> dict:
    frames, _, names, data = read_markers_csv(out / "markers.csv")
    result = {}
    for k, name in enumerate(names):
        if name not in truth.marker_names:
            continue
        j = truth.marker_names.index(name)
        visible = truth.marker_n_px[frames, j] >= 15
        tracked = data["tracked"][:, k]
        err = np.linalg.norm(data["positions"][:, k] - truth.marker_centres[frames, j], axis=1)
        result[name] = {"detection_rate": float(tracked[visible].mean()) if visible.any() else float("nan"),
                        "rmse_mm": float(np.sqrt(np.nanmean(err[tracked] ** 2)) * 1000) if tracked.any() else float("nan")}
    return result


def gain(estimated: np.ndarray, true: np.ndarray) -> float:
    """The instrument's gain: the slope, through the origin, of estimated on true rate (least squares; 1.00 is
    right, below 1 reads the twist low). NaN when the truth barely turns (rms below 0.1 per frame).

    >>> round(gain(np.array([0.9, -1.8, 2.7]), np.array([1.0, -2.0, 3.0])), 3)
    0.9
    """
    ok = np.isfinite(estimated) & np.isfinite(true)
    denominator = float(np.sum(true[ok] ** 2))
    if not ok.any() or denominator < 0.1 ** 2 * ok.sum():  # the truth barely turns (rms under 0.1 deg/frame)
        return float("nan")
    return float(np.sum(estimated[ok] * true[ok]) / denominator)


def gain_stderr(estimated: np.ndarray, true: np.ndarray) -> float:
    """Standard error of :func:`gain` from the scatter of the estimates about it, as if each frame's error were
    independent: how far a render's gain may fall from the instrument's own by the frames' noise alone. On
    short, slow recordings (a walk's forearm turns about 1 deg/frame) it is several hundredths.

    >>> t = np.tile([1.0, -1.0], 50)
    >>> round(gain_stderr(t + np.tile([0.1, 0.1, -0.1, -0.1], 25), t), 4)
    0.0101
    """
    ok = np.isfinite(estimated) & np.isfinite(true)
    g = gain(estimated, true)
    if not np.isfinite(g) or ok.sum() < 3:
        return float("nan")
    residual = estimated[ok] - g * true[ok]
    return float(np.sqrt(np.sum(residual ** 2) / (ok.sum() - 1) / np.sum(true[ok] ** 2)))


def score_twist(out: Path, truth, *, window_s: float = 1.0, min_rate_deg: float = 1.0,
                max_gap_fraction: float = 0.05) -> dict:
    est = read_twist_csv(out / "twist.csv")
    result = {}
    fps = truth.fps
    for link, d in est.items():
        if link not in truth.twist_increments_deg:
            continue
        true_rate = truth.twist_increments_deg[link][d["frame"]]
        rate = d["rate"]
        have = np.isfinite(rate)
        have[0] = False  # frame 0 has no increment
        fast = (np.abs(true_rate) >= min_rate_deg) & have
        direction_ok = d["direction"][fast] == np.sign(true_rate[fast])
        # The twist accumulated over a window is the change of the reported cumulative twist across it (the
        # sum of its rates when all are there). A window counts when at most 5 % of its frames have no rate: a
        # frame too thin in flows then costs the increment it missed, unless the keyframe match recovers it.
        w = int(round(window_s * fps))
        errors = []
        for s in range(1, len(rate) - w + 1, max(1, w // 2)):
            sl = slice(s, s + w)
            if (~have[sl]).sum() <= int(max_gap_fraction * w):
                errors.append(abs(d["twist"][s + w - 1] - d["twist"][s - 1] - np.sum(true_rate[sl])))
        result[link] = {
            "frames": int(len(rate)), "estimated_fraction": float(have[1:].mean()) if len(rate) > 1 else 0.0,
            "gain": gain(rate[have], true_rate[have]),
            "gain_stderr": gain_stderr(rate[have], true_rate[have]),
            "direction_accuracy": float(direction_ok.mean()) if fast.any() else float("nan"),
            "frames_true_rate_ge_1": int(fast.sum()),
            "rate_rmse_deg": float(np.sqrt(np.mean((rate[have] - true_rate[have]) ** 2))) if have.any() else float("nan"),
            "mean_abs_true_rate_deg": float(np.mean(np.abs(true_rate[have]))) if have.any() else float("nan"),
            "window_error_median_deg": float(np.median(errors)) if errors else float("nan"),
            "window_error_p90_deg": float(np.percentile(errors, 90)) if errors else float("nan"),
            "windows": len(errors),
            "final_twist_error_deg": float(d["twist"][-1] - np.sum(true_rate[1:])) if len(rate) > 1 else float("nan"),
            "max_abs_twist_deg": float(np.nanmax(np.abs(d["twist"]))),
        }
    return result


def evaluate(out: str | Path, recording: str | Path) -> dict:
    """Marker and twist figures of the run in ``out`` against the synthetic ``recording``'s ground truth."""
    from .synth.truth import SynthTruth

    out = Path(out)
    if not (out / "markers.csv").exists():
        raise InputError(f"{out}: no markers.csv (run 'twistcap run' or 'twistcap track' first)")
    truth = SynthTruth(recording)
    result = {"markers": score_markers(out, truth)}
    if (out / "twist.csv").exists():
        result["twist"] = score_twist(out, truth)
    return result


def format_evaluation(result: dict) -> str:
    lines = ["marker        detected   RMSE mm"]
    for name, m in result["markers"].items():
        lines.append(f"{name:<13} {100 * m['detection_rate']:7.2f} %  {m['rmse_mm']:7.2f}")
    if "twist" in result:
        lines.append("")
        header = ("link", "gain +- SE", "direction ok", "rate RMSE", "1-s window error", "final error",
                  "estimated")
        units = ("", "", "(|true|>=1)", "deg/frame", "median / p90 deg", "deg", "")
        widths = (13, 12, 12, 9, 16, 11, 9)
        lines.append("  ".join(f"{h:<{w}}" for h, w in zip(header, widths)).rstrip())
        lines.append("  ".join(f"{u:<{w}}" for u, w in zip(units, widths)).rstrip())
        for link, t in result["twist"].items():
            cells = (link, f"{t['gain']:.2f} +- {t.get('gain_stderr', float('nan')):.2f}",
                     f"{100 * t['direction_accuracy']:.1f} %", f"{t['rate_rmse_deg']:.3f}",
                     f"{t['window_error_median_deg']:.2f} / {t['window_error_p90_deg']:.2f}",
                     f"{t['final_twist_error_deg']:+.2f}", f"{100 * t['estimated_fraction']:.1f} %")
            lines.append("  ".join(f"{c:<{w}}" for c, w in zip(cells, widths)).rstrip())
    return "\n".join(lines)
