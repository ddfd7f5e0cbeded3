"""The data of the report's 3D viewer: markers, links, palm frames (measured, and turned by the truth where
there is one), the invisible markers' flows with the link frame and the six-bin vote, packed as base64 typed
arrays for ``viewer.js`` (shipped with the package: the page works from disk, offline)."""

from __future__ import annotations

import base64
import json
from importlib import resources
from pathlib import Path

import numpy as np

from ..io.results import read_markers_csv, read_palm_csv, read_twist_csv

#: The page carries at most this many flows in all (decimated evenly per frame beyond it).
MAX_FLOWS_IN_PAGE = 150_000


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode()


def viewer_data(results: Path, session: dict, truth=None) -> dict:
    """Everything the viewer draws, per frame position of markers.csv."""
    frames, times, names, data = read_markers_csv(results / "markers.csv")
    T = len(frames)
    links = [{"name": l["name"], "from": names.index(l["from"]), "to": names.index(l["to"]),
              "twist": bool(l.get("twist", False))}
             for l in session.get("config", {}).get("link", []) if l["from"] in names and l["to"] in names]
    out = {"fps": session.get("recording", {}).get("fps", 30.0), "frames": T, "names": names,
           "frame_numbers": frames.tolist(), "times": np.round(times, 4).tolist(), "links": links,
           "markers": _b64(data["positions"], "<f4"), "tracked": _b64(data["tracked"], "u1"),
           "palms": {}, "truth_palms": {}, "twist": {}, "flows": {}, "vertical": "-y"}
    palms = {}
    if (results / "palm.csv").exists() and frames.size:
        palms = {link: R[frames] for link, R in read_palm_csv(results / "palm.csv", int(frames.max()) + 1).items()}
        for link, R in palms.items():
            out["palms"][link] = _b64(R, "<f4")
    if (results / "twist.csv").exists():
        for link, d in read_twist_csv(results / "twist.csv").items():
            pos = np.searchsorted(frames, d["frame"])
            twist = np.full(T, np.nan)
            ok = pos < T
            twist[pos[ok]] = d["twist"][ok]
            rate = np.full(T, np.nan)
            rate[pos[ok]] = d["rate"][ok]
            out["twist"][link] = {"twist": _b64(twist, "<f4"), "rate": _b64(rate, "<f4")}
            if truth is not None and link in truth.twist_increments_deg and link in palms:
                inc = truth.twist_increments_deg[link]
                cum = np.cumsum(np.nan_to_num(inc))
                fr = np.clip(frames, 0, len(cum) - 1)
                true_twist = cum[fr] - cum[fr[0]]
                out["truth_palms"][link] = _b64(_turn_about_x(palms[link], np.radians(true_twist - twist)), "<f4")
    if (results / "flows.npz").exists():
        from ..io.flows import read_flows

        flows = read_flows(results / "flows.npz")
        total = sum(len(flows[f"{l}.start"]) for l in flows["links"])
        keep_every = max(1, int(np.ceil(total / MAX_FLOWS_IN_PAGE)))
        for link in flows["links"]:
            link = str(link)
            pos = np.searchsorted(frames, flows[f"{link}.frame"])
            offsets = flows[f"{link}.offsets"]
            rows = np.concatenate([np.arange(a, b)[::keep_every] for a, b in zip(offsets[:-1], offsets[1:])]) \
                if len(offsets) > 1 else np.zeros(0, int)
            counts = np.array([len(range(a, b)[::keep_every]) for a, b in zip(offsets[:-1], offsets[1:])])
            out["flows"][link] = {
                "position": pos.tolist(), "offsets": np.concatenate([[0], np.cumsum(counts)]).astype(int).tolist(),
                "start": _b64(flows[f"{link}.start"][rows], "<f4"),
                "delta": _b64(flows[f"{link}.delta"][rows].astype(np.float32), "<f4"),
                "kept": _b64(flows[f"{link}.kept"][rows], "u1"),
                "votes": flows[f"{link}.votes"].tolist(),
                "link_frame": _b64(flows[f"{link}.link_frame"], "<f4"),
                "valid_total": flows[f"{link}.valid_total"].tolist()}
        out["flows_decimated_by"] = keep_every
    return out


def _turn_about_x(R: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Each frame R (T, 3, 3) turned about its own first axis by ``angle`` (T,) radians (NaN: left NaN)."""
    c, s = np.cos(angle), np.sin(angle)
    turn = np.zeros((len(angle), 3, 3))
    turn[:, 0, 0] = 1
    turn[:, 1, 1], turn[:, 1, 2], turn[:, 2, 1], turn[:, 2, 2] = c, -s, s, c
    return R @ turn


def viewer_html(data: dict) -> str:
    """The viewer's markup, its data and its script, inline."""
    script = resources.files("twistcap.report").joinpath("viewer.js").read_text(encoding="utf-8")
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    return (
        "<div id='viewer'><canvas id='view3d' width='760' height='520'></canvas>"
        "<div class='controls'><button id='play' type='button'>play</button>"
        "<input id='slider' type='range' min='0' max='0' value='0' step='1'>"
        "<span id='frame-label'></span></div>"
        "<div class='legend'>drag: turn, wheel: zoom. Markers (grey: lost), links, camera at the origin, floor "
        "below the lowest marker (up is -y of the camera). Palm: <span style='color:#e8890c'>measured</span>, "
        "<span style='color:#2a9d3a'>truth</span>. Invisible-marker flows (drawn 4x): "
        "<span style='color:#1f77ff'>kept</span>, <span style='color:#999'>rejected</span>; link frame "
        "<span style='color:#d62728'>x_L</span> <span style='color:#2ca02c'>y_L</span> "
        "<span style='color:#1f3fbf'>z_L</span>; the six-bin vote of the frame in the corner.</div></div>"
        f"<script id='twistcap-data' type='application/json'>{payload}</script>"
        f"<script>{script}</script>")
