"""``twistcap report``: plots of a session and one self-contained HTML page."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_file
from ..io.results import read_markers_csv, read_twist_csv


def _figure_png(fig) -> str:
    buf = io.BytesIO()
    fig.tight_layout()  # labels inside the figure; a "tight" bounding box would draw it twice (25 % slower)
    fig.savefig(buf, format="png", dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def plot_twist(results: Path, truth=None):
    import matplotlib.pyplot as plt

    twist = read_twist_csv(results / "twist.csv")
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for link, d in twist.items():
        line, = axes[0].plot(d["time_s"], d["twist"], label=f"{link} (twistcap)")
        axes[1].plot(d["time_s"], d["rate"], color=line.get_color(), lw=1)
        if truth is not None and link in truth.twist_increments_deg:
            inc = truth.twist_increments_deg[link][d["frame"]]
            axes[0].plot(d["time_s"], np.cumsum(inc) - inc[0], "--", color=line.get_color(), lw=1,
                         label=f"{link} (truth)")
            axes[1].plot(d["time_s"], inc, "--", color=line.get_color(), lw=0.8)
    axes[0].set_ylabel("twist (deg)")
    axes[1].set_ylabel("rate (deg/frame)")
    axes[1].set_xlabel("time (s)")
    axes[0].legend(fontsize=8, ncol=2)
    for ax in axes:
        ax.grid(alpha=0.3)
    return fig


def plot_angles(results: Path, session: dict):
    """Elbow flexion (from the markers) and pronation/supination (the cumulative twist) per side, and the
    twist's confidence: the angles a clinician reads, with where to trust them."""
    import matplotlib.pyplot as plt

    from ..io.results import session_links
    from ..kinematics import arm_angles

    _, times, names, data = read_markers_csv(results / "markers.csv")
    twist = read_twist_csv(results / "twist.csv") if (results / "twist.csv").exists() else None
    angles = arm_angles(data["positions"], names, session_links(session, str(results / "session.json")), twist)
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    for name, values in angles.items():
        axes[0 if name.startswith("elbow") else 1].plot(times, values, lw=1, label=name)
    for link, d in (twist or {}).items():
        axes[2].plot(d["time_s"], d["confidence"], lw=0.8, label=link)
    for ax, label in zip(axes, ("elbow flexion (deg)", "pronation/supination (deg,\nrelative to frame 0)",
                                "twist confidence")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7, ncol=4)
    axes[2].set_ylim(0, 1)
    axes[2].set_xlabel("time (s)")
    return fig


def plot_markers(results: Path):
    import matplotlib.pyplot as plt

    _, times, names, data = read_markers_csv(results / "markers.csv")
    fig, axes = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
    for k, name in enumerate(names):
        for c in range(3):
            axes[c].plot(times, data["positions"][:, k, c], lw=1, label=name if c == 0 else None)
    for c, axis in enumerate("xyz"):
        axes[c].set_ylabel(f"{axis} (m)")
        axes[c].grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=3)
    axes[2].set_xlabel("time (s)  -  camera frame: x right, y down, z forward")
    return fig


def plot_timeline(results: Path, fill_gap_frames: int = 10):
    """Each marker along time: tracked, lost for a short gap (what export --fill-gaps fills), lost for long."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    _, times, names, data = read_markers_csv(results / "markers.csv")
    state = np.where(data["tracked"], 0, 2).astype(float)
    for k in range(len(names)):
        lost = ~data["tracked"][:, k]
        start = None
        for t in range(len(lost) + 1):
            if t < len(lost) and lost[t]:
                start = t if start is None else start
            elif start is not None:
                inner = start > 0 and t < len(lost)  # a gap with tracked frames on both sides
                if inner and t - start <= fill_gap_frames:
                    state[start:t, k] = 1
                start = None
    fig, ax = plt.subplots(figsize=(9, 0.35 * len(names) + 1.0))
    extent = (float(times[0]) if len(times) else 0.0, float(times[-1]) if len(times) else 1.0, len(names) - 0.5, -0.5)
    ax.imshow(state.T, aspect="auto", interpolation="nearest", extent=extent,
              cmap=ListedColormap(["#3a9d4a", "#f2b53a", "#d9534f"]), vmin=0, vmax=2)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.set_xlabel(f"time (s)  -  green: tracked, amber: gap of <= {fill_gap_frames} frames (filled by export "
                  f"--fill-gaps {fill_gap_frames}), red: lost")
    return fig


def _table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(value) -> str:
    if isinstance(value, float):
        return "-" if value != value else f"{value:.3g}" if abs(value) < 100 else f"{value:.1f}"
    return str(value)


def _find_truth(session: dict, truth):
    """The synthetic ground truth: the one given, or the recording's own truth/ folder when it has one."""
    from ..synth.truth import SynthTruth

    if truth is not None:
        return SynthTruth(truth)
    path = Path(session.get("recording", {}).get("path", ""))
    if (path / "truth" / "scene.npz").exists():
        try:
            return SynthTruth(path)
        except InputError:
            return None
    return None


def write_report(results: str | Path, *, truth: str | Path | None = None) -> Path:
    """Write ``results/report.html`` (see :func:`_write_report`); results files with unexpected contents are
    one :class:`InputError`."""
    try:
        return _write_report(results, truth=truth)
    except (KeyError, TypeError, AttributeError, IndexError) as exc:
        raise InputError(f"{results}: session.json or eval.json does not hold what twistcap writes "
                         f"({type(exc).__name__}: {exc})") from None


def _write_report(results: str | Path, *, truth: str | Path | None = None) -> Path:
    """Write ``results/report.html``: summary, the interactive 3D view, marker timeline, twist (with the truth
    and the scores of eval.json where known), joint angles, per-stage timing and the resolved configuration.
    The page is self-contained (opens from disk, offline). Returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    from .._configload import to_toml
    from .viewer import viewer_data, viewer_html

    results = Path(results)
    session_file = results / "session.json"
    if not session_file.exists() or not (results / "markers.csv").exists():
        raise InputError(f"{results}: holds no finished run (no session.json and markers.csv; run 'twistcap run')")
    from ..io.recording import read_json

    session = read_json(session_file, "session.json")
    if "recording" not in session or "quality" not in session:
        raise InputError(f"{session_file}: not a twistcap session.json")
    truth_obj = _find_truth(session, truth)
    rec, timing = session["recording"], session.get("timing", {})
    parts = [f"<h1>twistcap session</h1><p>{html.escape(str(rec.get('path')))} ({html.escape(str(rec.get('layout', rec.get('source', ''))))}, "
             f"{rec.get('width')}x{rec.get('height')} at {rec.get('fps')} fps): {session['frames_processed']} frames "
             f"processed at {timing.get('frames_per_second')} frames/s, ended {html.escape(str(session.get('ended', '?')))}; "
             f"twistcap {html.escape(str(session.get('twistcap_version')))}</p>"]
    if "live" in session:
        live = session["live"]
        parts.append("<p>Live: " + html.escape(f"{live['frames_captured']} frames captured, {live['frames_dropped']} "
                                               f"dropped, {live['achieved_fps']} frames/s, latency "
                                               f"{live.get('latency_ms', {})}") + "</p>")
    parts.append("<h2>3D view</h2>" + viewer_html(viewer_data(results, session, truth_obj)))
    if (results / "overlay.mp4").exists():
        parts.append("<p>Overlay video: <a href='overlay.mp4'>overlay.mp4</a></p><video src='overlay.mp4' controls "
                     "width='640'></video>")
    q = session["quality"]
    parts.append("<h2>Markers</h2>" + _table(["marker", "tracked"], [[k, f"{100 * v['tracked_fraction']:.1f} %"]
                                                                    for k, v in q["markers"].items()]))
    parts.append(f"<img alt='marker timeline' src='data:image/png;base64,{_figure_png(plot_timeline(results))}'>")
    if "twist" in q:
        parts.append("<h2>Twist</h2>" + _table(
            ["link", "rate estimated", "mean flows", "mean confidence"],
            [[k, f"{100 * v['estimated_fraction']:.1f} %", v["mean_flows"], v["mean_confidence"]]
             for k, v in q["twist"].items()]))
    if (results / "eval.json").exists():
        from ..io.recording import read_json

        ev = read_json(results / "eval.json", "eval.json")
        if "twist" in ev:
            parts.append("<h3>Against the ground truth (eval.json)</h3>" + _table(
                ["link", "gain", "direction ok", "rate RMSE deg/frame", "1-s window error deg (median)",
                 "final error deg"],
                [[k, v.get("gain", float("nan")), f"{100 * v['direction_accuracy']:.1f} %", v["rate_rmse_deg"],
                  v["window_error_median_deg"], v.get("final_twist_error_deg", float("nan"))]
                 for k, v in ev["twist"].items()]))
        if "markers" in ev:
            parts.append(_table(["marker", "detection rate", "RMSE mm"],
                                [[k, v["detection_rate"], v["rmse_mm"]] for k, v in ev["markers"].items()]))
    figures = [("Marker positions", plot_markers(results))]
    if (results / "twist.csv").exists():
        figures.insert(0, ("Twist rate and cumulative twist" + (" (dashed: truth)" if truth_obj else ""),
                           plot_twist(results, truth_obj)))
    if session.get("config", {}).get("link"):  # track outputs too: elbow flexion needs only the markers
        figures.insert(1 if (results / "twist.csv").exists() else 0, ("Joint angles", plot_angles(results, session)))
    for title, fig in figures:
        parts.append(f"<h2>{title}</h2><img alt='{title}' src='data:image/png;base64,{_figure_png(fig)}'>")
    ms = timing.get("ms_per_frame", {})
    parts.append("<h2>Time per frame</h2>" + _table(["stage", "ms per frame"], [[k, v] for k, v in ms.items()]))
    parts.append("<h2>Configuration (resolved)</h2><pre>" + html.escape(to_toml(session.get("config", {}))) + "</pre>")
    page = ("<!doctype html><html lang='en'><meta charset='utf-8'><title>twistcap report</title><style>"
            "body{font-family:sans-serif;max-width:64em;margin:auto;padding:0 1em}td,th{padding:2px 10px;"
            "border-bottom:1px solid #ddd;text-align:left}#view3d{border:1px solid #ccc;cursor:grab}"
            ".controls{display:flex;gap:1em;align-items:center;margin:.4em 0}#slider{flex:1}"
            ".legend{font-size:.85em;color:#444}pre{background:#f6f6f6;padding:.6em;overflow:auto;max-height:30em}"
            "img{max-width:100%}</style><body>" + "\n".join(parts) + "</body></html>")
    out = results / "report.html"
    with atomic_file(out) as fh:
        fh.write(page)
    return out
