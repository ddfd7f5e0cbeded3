"""``twistcap report``: plots of a session and one self-contained HTML page."""

from __future__ import annotations

import base64
import io
import json
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_file
from ..io.results import read_markers_csv, read_palm_csv, read_twist_csv


def _figure_png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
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


def plot_pose(results: Path, session: dict, frame_position: int | None = None):
    """3D view of one frame: markers, links and the palm frames (a cuboid turned with the twist)."""
    import matplotlib.pyplot as plt

    frames, _, names, data = read_markers_csv(results / "markers.csv")
    pos = data["positions"]
    i = frame_position if frame_position is not None else int(np.argmax(np.isfinite(pos).all(axis=(1, 2)))
                                                               if np.isfinite(pos).all(axis=(1, 2)).any() else 0)
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    p = pos[i]
    ax.scatter(p[:, 0], p[:, 2], -p[:, 1], s=30)
    for k, n in enumerate(names):
        if np.isfinite(p[k]).all():
            ax.text(p[k, 0], p[k, 2], -p[k, 1], n, fontsize=7)
    for link in session["config"].get("link", []):
        a, b = names.index(link["from"]), names.index(link["to"])
        ax.plot([p[a, 0], p[b, 0]], [p[a, 2], p[b, 2]], [-p[a, 1], -p[b, 1]], "k-", lw=2)
    if (results / "palm.csv").exists():
        palms = read_palm_csv(results / "palm.csv", int(frames[i]) + 1)
        for link in session["config"].get("link", []):
            R = palms.get(link["name"], np.full((1, 3, 3), np.nan))[-1]
            o = p[names.index(link["to"])]  # palm.csv's origin: the link's `to` marker
            if not (np.isfinite(R).all() and np.isfinite(o).all()):
                continue
            half = np.array([0.09, 0.045, 0.015])
            corners = np.array([[sx, sy, sz] for sx in (0, 2) for sy in (-1, 1) for sz in (-1, 1)]) * half
            c = corners @ R.T + o
            for e in ((0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7)):
                ax.plot(c[list(e), 0], c[list(e), 2], -c[list(e), 1], color="tab:orange", lw=1)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("depth z (m)")
    ax.set_zlabel("up -y (m)")
    ax.set_title(f"frame position {i}")
    return fig


def write_report(results: str | Path, *, truth: str | Path | None = None) -> Path:
    """Write ``results/report.html`` (plots embedded) and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    results = Path(results)
    truth_obj = None
    if truth is not None:
        from ..synth.truth import SynthTruth

        truth_obj = SynthTruth(truth)
    session = json.loads((results / "session.json").read_text())
    parts = [f"<h1>twistcap session</h1><p>{session['recording']['path']} - {session['frames_processed']} frames, "
             f"{session['timing']['frames_per_second']} frames/s, twistcap {session['twistcap_version']}</p>"]
    q = session["quality"]
    rows = "".join(f"<tr><td>{k}</td><td>{100 * v['tracked_fraction']:.1f} %</td></tr>" for k, v in q["markers"].items())
    parts.append(f"<h2>Markers</h2><table><tr><th>marker</th><th>tracked</th></tr>{rows}</table>")
    if "twist" in q:
        rows = "".join(f"<tr><td>{k}</td><td>{100 * v['estimated_fraction']:.1f} %</td><td>{v['mean_flows']}</td>"
                       f"<td>{v['mean_confidence']}</td></tr>" for k, v in q["twist"].items())
        parts.append(f"<h2>Twist</h2><table><tr><th>link</th><th>rate estimated</th><th>mean flows</th>"
                     f"<th>mean confidence</th></tr>{rows}</table>")
    if (results / "eval.json").exists():
        ev = json.loads((results / "eval.json").read_text())
        if "twist" in ev:
            rows = "".join(f"<tr><td>{k}</td><td>{100 * v['direction_accuracy']:.1f} %</td>"
                           f"<td>{v['rate_rmse_deg']:.3f}</td><td>{v['window_error_median_deg']:.2f}</td></tr>"
                           for k, v in ev["twist"].items())
            parts.append("<h2>Against ground truth</h2><table><tr><th>link</th><th>direction ok</th>"
                         f"<th>rate RMSE (deg/frame)</th><th>1-s window error (deg)</th></tr>{rows}</table>")
    figures = [("Markers", plot_markers(results))]
    if (results / "twist.csv").exists():
        figures.insert(0, ("Twist", plot_twist(results, truth_obj)))
        figures.append(("Pose, links and palm", plot_pose(results, session)))
    if session.get("config", {}).get("link"):  # track outputs too: elbow flexion needs only the markers
        figures.insert(1 if (results / "twist.csv").exists() else 0, ("Joint angles", plot_angles(results, session)))
    for title, fig in figures:
        parts.append(f"<h2>{title}</h2><img src='data:image/png;base64,{_figure_png(fig)}'>")
    html = ("<!doctype html><meta charset='utf-8'><title>twistcap report</title><style>body{font-family:sans-serif;"
            "max-width:60em;margin:auto}td,th{padding:2px 10px;border-bottom:1px solid #ddd}</style>"
            + "\n".join(parts))
    out = results / "report.html"
    with atomic_file(out) as fh:
        fh.write(html)
    return out
