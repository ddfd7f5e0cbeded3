"""What a session produces: one :class:`FrameResult` per frame, and a :class:`RunResult` for the whole run.

Markers are metres in the camera frame with NaN for missing samples; twist angles are degrees (column names
say so), rates per frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .twist import TwistEstimate
from .types import MarkerObservation


@dataclass(frozen=True, eq=False)
class FrameResult:
    """The results of one frame: every configured marker (config order) and every twist link's estimate.

    ``twist`` is empty when the session tracks markers only. Each estimate carries the link's 3D flows
    (``estimate.flow``) and which of them the fit kept (``estimate.kept``).
    """

    index: int
    time_s: float
    markers: tuple[MarkerObservation, ...]
    twist: tuple[TwistEstimate, ...] = ()

    def marker(self, name: str) -> MarkerObservation:
        """The observation of marker ``name``."""
        for m in self.markers:
            if m.name == name:
                return m
        raise KeyError(name)


class SessionStats:
    """Running counts over the frames of a session, for the ``quality`` block of session.json."""

    def __init__(self, marker_names: list[str], twist_links: list[str]) -> None:
        self.frames = 0
        self.tracked = {name: 0 for name in marker_names}
        self.links = {name: {"estimated": 0, "flows": 0, "confidence": 0.0} for name in twist_links}

    def add(self, result: FrameResult) -> None:
        self.frames += 1
        for m in result.markers:
            self.tracked[m.name] += m.tracked
        for e in result.twist:
            if np.isfinite(e.rate_deg):
                st = self.links[e.link]
                st["estimated"] += 1
                st["flows"] += e.n_flows
                st["confidence"] += e.confidence

    def quality(self) -> dict:
        n = self.frames
        out = {"markers": {name: {"tracked_frames": k, "tracked_fraction": round(k / max(n, 1), 4)}
                           for name, k in self.tracked.items()}}
        if self.links:
            out["twist"] = {name: {"estimated_frames": st["estimated"],
                                   "estimated_fraction": round(st["estimated"] / max(n - 1, 1), 4),
                                   "mean_flows": round(st["flows"] / max(st["estimated"], 1), 1),
                                   "mean_confidence": round(st["confidence"] / max(st["estimated"], 1), 3)}
                            for name, st in self.links.items()}
        return out


@dataclass(frozen=True, eq=False)
class LinkTwistSeries:
    """One twist link through a run; arrays are (T,) over the processed frames.

    ``rate_deg`` is the twist increment from the previous processed frame at the link's ``to`` end (NaN where
    it could not be estimated), ``twist_deg`` the cumulative twist there; ``proximal_twist_deg`` the same at the
    ``from`` end (the twist profile along the link, docs/conventions.md).
    """

    link: str
    rate_deg: np.ndarray
    twist_deg: np.ndarray
    proximal_twist_deg: np.ndarray
    direction: np.ndarray
    n_flows: np.ndarray
    confidence: np.ndarray


@dataclass(frozen=True, eq=False)
class RunResult:
    """A whole session in memory.

    Attributes
    ----------
    frames : (T,) int
        Frame numbers as the recording (or camera) numbered them.
    times_s : (T,) float
        Seconds since the first frame.
    marker_names : list of str
    markers : (T, N, 3) float
        Metres, camera frame; NaN where a marker was lost.
    twist : dict
        Link name -> :class:`LinkTwistSeries`.
    session : dict
        What session.json holds (configuration, recording, timing, quality, how the session ended).
    out : Path or None
        Where the outputs were written.
    """

    frames: np.ndarray
    times_s: np.ndarray
    marker_names: list[str]
    markers: np.ndarray
    twist: dict[str, LinkTwistSeries]
    session: dict
    out: Path | None = None


@dataclass
class ResultCollector:
    """Gathers :class:`FrameResult` s into the arrays of a :class:`RunResult`."""

    marker_names: list[str]
    frames: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    measured: list[np.ndarray] = field(default_factory=list)
    estimates: list[tuple] = field(default_factory=list)  # per frame: its links' TwistEstimates, without flows
    smoothed: np.ndarray | None = None  # (T, N, 3) after :meth:`smooth`

    def add(self, result: FrameResult) -> None:
        self.frames.append(result.index)
        self.times.append(result.time_s)
        nan = np.full(3, np.nan)
        self.positions.append(np.stack([m.position if m.tracked else nan for m in result.markers])
                              if result.markers else np.zeros((0, 3)))
        self.measured.append(np.stack([(m.measured if m.measured is not None else m.position) if m.tracked else nan
                                       for m in result.markers]) if result.markers else np.zeros((0, 3)))
        self.estimates.append(tuple(replace(e, flow=None, kept=None, votes=None) for e in result.twist))

    def smooth(self, fps: float) -> None:
        """Two-way smoothed markers from the frames' own measurements (markers.smoothing)."""
        from .markers.smoothing import smooth_trajectories

        if self.frames:
            self.smoothed = smooth_trajectories(np.stack(self.measured), np.asarray(self.times), fps)

    def carry_with_final_profile(self) -> None:
        """Each link's rates carried to its ``to`` end with the twist profile learnt by the end of the recording
        (:func:`twistcap.twist.hindsight.with_final_profile`)."""
        from .twist.hindsight import with_final_profile

        where: dict[str, list[tuple[int, int]]] = {}
        for t, row in enumerate(self.estimates):
            for i, e in enumerate(row):
                where.setdefault(e.link, []).append((t, i))
        rows = [list(row) for row in self.estimates]
        for places in where.values():
            for (t, i), e in zip(places, with_final_profile([rows[t][i] for t, i in places])):
                rows[t][i] = e
        self.estimates = [tuple(row) for row in rows]

    def finish(self, session: dict, out: Path | None) -> RunResult:
        T, N = len(self.frames), len(self.marker_names)
        markers = self.smoothed if self.smoothed is not None else \
            (np.stack(self.positions).astype(np.float64) if T else np.zeros((0, N, 3)))
        links: dict[str, list[tuple]] = {}
        for row in self.estimates:
            for e in row:
                links.setdefault(e.link, []).append((e.rate_deg, e.twist_deg, e.proximal_twist_deg, e.direction,
                                                     e.n_flows, e.confidence))
        twist = {}
        for name, rows in links.items():
            cols = list(zip(*rows)) if rows else [()] * 6
            twist[name] = LinkTwistSeries(name, np.asarray(cols[0], float), np.asarray(cols[1], float),
                                          np.asarray(cols[2], float), np.asarray(cols[3], int),
                                          np.asarray(cols[4], int), np.asarray(cols[5], float))
        return RunResult(np.asarray(self.frames, dtype=np.int64), np.asarray(self.times, dtype=np.float64),
                         list(self.marker_names), markers, twist, session, out)


__all__ = ["FrameResult", "LinkTwistSeries", "ResultCollector", "RunResult", "SessionStats"]
