"""flows.npz: the invisible markers' 3D flows of each frame, kept and rejected, the link frame and the paper's
six-bin vote, and each marker's search window (what the viewer and the overlay video draw).

Per link ``L`` (a NumPy ``.npz``, docs/formats.md):

=====================  ==============  ==========================================================
``L.frame``            (K,) int64      frame numbers with flows
``L.offsets``          (K+1,) int64    rows of frame k are ``offsets[k]:offsets[k+1]``
``L.start``            (M, 3) float32  flow start, metres, camera frame (previous frame)
``L.delta``            (M, 3) float16  end - start, metres
``L.kept``             (M,) bool       the fit used the flow
``L.valid_total``      (K,) int32      valid flows before decimation
``L.votes``            (K, 6) int32    +x, -x, +y, -y, +z, -z counts (-1 when not counted)
``L.link_frame``       (K, 3, 3) f32   columns x_L, y_L, z_L
=====================  ==============  ==========================================================

plus ``links`` (names), ``markers`` (names), ``window_frame`` (T,) and ``windows`` (T, N, 4) int16 (u0, u1,
v0, v1; -1 unknown). At most ``max_per_frame`` valid flows per link and frame are kept, evenly spread, so a
10,000-frame run stays a few tens of megabytes.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError

FORMAT_VERSION = 1
VOTE_BINS = ("+x", "-x", "+y", "-y", "+z", "-z")


class FlowRecorder:
    """Collects the flows of a stream of :class:`~twistcap.results.FrameResult` for :meth:`save`."""

    def __init__(self, marker_names: list[str], max_per_frame: int = 80) -> None:
        self.marker_names = list(marker_names)
        self.max_per_frame = max_per_frame
        self.links: dict[str, dict[str, list]] = {}
        self.window_frames: list[int] = []
        self.windows: list[np.ndarray] = []

    def add(self, result) -> None:
        w = np.full((len(self.marker_names), 4), -1, dtype=np.int16)
        for i, m in enumerate(result.markers):
            if m.window is not None:
                w[i] = m.window
        self.window_frames.append(result.index)
        self.windows.append(w)
        for e in result.twist:
            flow = e.flow
            if flow is None or not len(flow.start):
                continue
            d = self.links.setdefault(e.link, {k: [] for k in ("frame", "start", "delta", "kept", "valid_total",
                                                                 "votes", "link_frame")})
            ok = np.flatnonzero(flow.valid & np.isfinite(flow.start).all(1) & np.isfinite(flow.end).all(1))
            total = len(ok)
            if len(ok) > self.max_per_frame:
                ok = ok[np.linspace(0, len(ok) - 1, self.max_per_frame).round().astype(int)]
            kept = e.kept[ok] if e.kept is not None and len(e.kept) == len(flow.start) else np.zeros(len(ok), bool)
            d["frame"].append(result.index)
            d["start"].append(flow.start[ok].astype(np.float32))
            d["delta"].append((flow.end[ok] - flow.start[ok]).astype(np.float16))
            d["kept"].append(kept.astype(bool))
            d["valid_total"].append(total)
            d["votes"].append([e.votes[b] for b in VOTE_BINS] if e.votes else [-1] * 6)
            d["link_frame"].append(e.link_frame if e.link_frame is not None else np.full((3, 3), np.nan))

    def arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {"format_version": np.array(FORMAT_VERSION),
                                      "links": np.array(list(self.links), dtype=str),
                                      "markers": np.array(self.marker_names, dtype=str),
                                      "window_frame": np.array(self.window_frames, dtype=np.int64),
                                      "windows": np.array(self.windows, dtype=np.int16).reshape(-1, len(self.marker_names), 4)}
        for link, d in self.links.items():
            sizes = [len(s) for s in d["start"]]
            out[f"{link}.frame"] = np.array(d["frame"], dtype=np.int64)
            out[f"{link}.offsets"] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
            out[f"{link}.start"] = np.concatenate(d["start"]).reshape(-1, 3)
            out[f"{link}.delta"] = np.concatenate(d["delta"]).reshape(-1, 3)
            out[f"{link}.kept"] = np.concatenate(d["kept"]).astype(bool)
            out[f"{link}.valid_total"] = np.array(d["valid_total"], dtype=np.int32)
            out[f"{link}.votes"] = np.array(d["votes"], dtype=np.int32).reshape(-1, 6)
            out[f"{link}.link_frame"] = np.array(d["link_frame"], dtype=np.float32).reshape(-1, 3, 3)
        return out

    def save(self, path: str | Path) -> Path:
        """Write flows.npz whole or not at all."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        try:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **self.arrays())
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return path


def read_flows(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a flows.npz, checked (one clear error naming the file when it is damaged)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no flows file (run 'twistcap run' without --no-flows)")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as exc:  # numpy raises many kinds on a damaged archive; all mean the same to a user
        raise InputError(f"{path}: damaged flows file ({type(exc).__name__})") from None
    try:
        version = int(arrays.get("format_version", -1))
    except (TypeError, ValueError):
        version = -1
    if version != FORMAT_VERSION:
        raise InputError(f"{path}: not a twistcap flows file of format {FORMAT_VERSION}")
    for link in arrays.get("links", []):
        need = [f"{link}.{k}" for k in ("frame", "offsets", "start", "delta", "kept", "votes", "link_frame")]
        missing = [k for k in need if k not in arrays]
        if missing:
            raise InputError(f"{path}: damaged flows file (missing {', '.join(missing)})")
        n, offsets = len(arrays[f"{link}.frame"]), arrays[f"{link}.offsets"]
        if len(offsets) != n + 1 or offsets[-1] != len(arrays[f"{link}.start"]) or \
                len(arrays[f"{link}.delta"]) != len(arrays[f"{link}.start"]):
            raise InputError(f"{path}: damaged flows file (the sizes of {link}'s arrays disagree)")
    return arrays
