"""Export a finished session's output folder in one of the supported formats (``twistcap export``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

DEFAULT_NAMES = {"c3d": "markers.c3d", "trc": "markers.trc", "csv": "markers_wide.csv", "bvh": "skeleton.bvh",
                 "mot": "angles.mot"}


@dataclass(frozen=True)
class ExportSummary:
    path: Path
    format: str
    frames: int
    rows: int  # frames written (mot leaves out rows with a missing value)
    markers: int
    fps: float
    missing_fraction: float
    columns: tuple[str, ...] = ()

    def describe(self) -> str:
        if self.format == "bvh":
            return (f"wrote {self.path}: {self.frames} frames, skeleton from the session's links, twist from "
                    f"palm.csv (lab frame, Y up, cm)")
        if self.format == "mot":
            return (f"wrote {self.path}: {self.rows} of {self.frames} frames, {', '.join(self.columns)} (degrees; "
                    f"pro_sup relative to the first frame)")
        lab = "" if self.format == "csv" else "; lab frame, Y up, mm"
        return (f"wrote {self.path}: {self.frames} frames, {self.markers} markers at {self.fps:g} Hz "
                f"({100 * self.missing_fraction:.1f} % samples missing{lab})")


def _frame_positions(frames: np.ndarray, twist: dict) -> dict:
    """twist.csv series re-indexed by the position of their frame number in markers.csv (frame numbers may
    start anywhere and skip, e.g. frames dropped in live capture)."""
    where = {int(f): i for i, f in enumerate(frames)}
    out = {}
    for link, d in twist.items():
        pos = np.array([where.get(int(f), -1) for f in d["frame"]], dtype=int)
        out[link] = {**d, "frame": pos}
    return out


def export_results(results: str | Path, fmt: str, out: str | Path | None = None, *, fill_gaps: int = 0,
                   lowpass_hz: float = 0.0) -> ExportSummary:
    """Write the session in ``results`` as ``fmt`` (c3d, trc, csv, bvh or mot) to ``out`` (default: the
    format's file name in ``results``). Gaps of up to ``fill_gaps`` frames are filled (cubic spline) and
    ``lowpass_hz`` applies a zero-lag Butterworth filter first (docs/formats.md)."""
    from ..io.recording import read_json
    from ..io.results import read_markers_csv, read_twist_csv, session_links
    from ..kinematics import fill_gaps as fill, lowpass
    from . import link_chains, write_bvh, write_c3d, write_csv_wide, write_mot, write_trc

    if fmt not in DEFAULT_NAMES:
        raise InputError(f"export format {fmt!r}: choose from {', '.join(DEFAULT_NAMES)}")
    results = Path(results)
    frames, _, names, data = read_markers_csv(results / "markers.csv")
    session_file = results / "session.json"
    session = read_json(session_file, "session.json")
    fps = session.get("recording", {}).get("fps") if isinstance(session.get("recording"), dict) else None
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise InputError(f"{session_file}: no recording fps")
    fps = float(fps)
    x = data["positions"]
    if fill_gaps:
        x = fill(x, max_gap=fill_gaps)
    if lowpass_hz:
        x = lowpass(x, fps, lowpass_hz)
    out = Path(out) if out is not None else results / DEFAULT_NAMES[fmt]
    missing = float(np.mean(~np.isfinite(x).all(axis=2))) if x.size else 0.0
    rows, columns = len(x), ()
    if fmt in ("bvh", "mot"):
        links = session_links(session, str(session_file))
    if fmt == "bvh":
        from ..io.results import read_palm_csv

        palms = {}
        if (results / "palm.csv").exists():
            by_link = _palms_by_position(read_palm_csv(results / "palm.csv", int(frames.max()) + 1), frames)
            palms = {(l.from_, l.to): by_link[l.name] for l in links if l.name in by_link}
        write_bvh(out, x, names, fps, link_chains(links), palms)
    elif fmt == "mot":
        from ..kinematics import arm_angles

        twist = _frame_positions(frames, read_twist_csv(results / "twist.csv")) \
            if (results / "twist.csv").exists() else None
        angles = arm_angles(x, names, links, twist)
        if lowpass_hz:  # the markers were filtered; the twist gets the same filter (elbow flexion follows them)
            angles = {k: lowpass(v, fps, lowpass_hz) if k.startswith("pro_sup_") else v for k, v in angles.items()}
        rows, columns = write_mot(out, np.arange(len(x)) / fps, angles), tuple(angles)
    else:
        {"c3d": write_c3d, "trc": write_trc, "csv": write_csv_wide}[fmt](out, x, names, fps)
    return ExportSummary(out, fmt, len(x), rows, len(names), fps, missing, columns)


def _palms_by_position(palms: dict[str, np.ndarray], frames: np.ndarray) -> dict[str, np.ndarray]:
    """read_palm_csv indexes by frame number; the trajectories by position in markers.csv."""
    return {link: R[frames] for link, R in palms.items()}
