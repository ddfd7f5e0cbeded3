"""Twist of one link through a recording: the stateful part (last rate, cumulative twist, palm frame).

Per frame: select the link's surface points in the previous frame, predict where each will be (the link's
rigid motion from its markers, turned by the last measured rate about the estimated limb axis), match them
by HCH, and estimate the twist increment (robust rigid fit, or the paper's vote). The cumulative twist is
also measured against a keyframe, kept while the link turns less than ``keyframe_max_deg`` from it, and the
two are fused by their variances: frame-to-frame errors add up as a random walk, errors against one keyframe
do not. (Alternatives kept as options: with ``frame_gap`` k > 1, matching frame t-k instead and averaging;
a scalar Kalman filter on the rate.)
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..config import LinkSpec, SessionConfig
from ..flow import hch_flow, sample_markers, surface_normals
from ..flow.hch import FlowFrame
from ..geometry import axis_angle_matrix, minimal_rotation, normalize
from ..types import CameraModel, Flow3D, MarkerObservation
from .estimate import fit_twist, vote
from .link import link_frame, link_motion
from .select import limb_surface, link_region

STDERR_INFLATION = 1.8  # measured: actual rate errors are ~1.8x the linearised standard error (docs/method.md)


@dataclass(frozen=True, eq=False)
class TwistEstimate:
    """One link, one frame. ``rate_deg`` is NaN when it could not be estimated (e.g. a marker lost)."""

    link: str
    direction: int
    rate_deg: float
    twist_deg: float
    n_flows: int
    confidence: float
    measured_rate_deg: float  # before smoothing
    stderr_deg: float
    palm: np.ndarray  # (3, 3) hand frame: the link frame carried along and turned by the twist (NaN if unknown)
    palm_origin: np.ndarray  # (3,) the link's ``to`` marker
    flow: Flow3D | None = None  # the link's flows from the previous frame (None when not estimated)
    kept: np.ndarray | None = None  # (M,) bool over ``flow``: the flows the fit used
    proximal_twist_deg: float = float("nan")  # cumulative twist at the ``from`` end (docs/conventions.md)


def _depth_sigmas(flow: Flow3D) -> dict:
    """The valid flows' depth standard deviations for fit_twist (none when the flow stage measured none)."""
    if not len(flow.start_sigma_m):
        return {}
    return {"start_sigma": flow.start_sigma_m[flow.valid], "end_sigma": flow.end_sigma_m[flow.valid]}


class LinkTwist:
    def __init__(self, link: LinkSpec, session: SessionConfig, camera: CameraModel, *, stereo: bool = False) -> None:
        self.link = link
        self.others = [(o.from_, o.to) for o in session.link if o.name != link.name]
        self.config = session.twist.for_sensor(stereo, refined_positions=session.flow.refine == "lk")
        self.flow_config = session.flow
        self.camera = camera
        self.rate = 0.0  # radians per frame, filtered
        self.rate_var = (math.radians(10.0)) ** 2  # unknown at first
        self.have_rate = False
        self.twist = 0.0  # radians, cumulative
        self.palm: np.ndarray | None = None
        self.history: deque = deque(maxlen=self.config.frame_gap + 1)  # (ff, ends, twist, others) per frame
        self._samples: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # frame -> (invisible markers, limb axis)
        self.twist_var = 0.0  # variance of the cumulative twist (keyframe fusion), radians^2
        self.keyframe: tuple | None = None  # (ff, ends, twist, variance, others)

    def _ends(self, observations: dict[str, MarkerObservation]) -> tuple[np.ndarray, np.ndarray] | None:
        a, b = observations.get(self.link.from_), observations.get(self.link.to)
        if a is None or b is None or not (a.tracked and b.tracked):
            return None
        return np.asarray(a.position, float), np.asarray(b.position, float)

    def _sampled(self, ff: FlowFrame, ends, others) -> tuple[np.ndarray, np.ndarray]:
        """The link's invisible markers in ``ff`` and its limb axis there (memoised: a frame is the start of
        two matches, from the previous frame and from the keyframe). Keyed by frame number: an ``id()`` can be
        reused once a frame is freed."""
        key = ff.index
        if key not in self._samples:
            mask = link_region(ff.points, ends[0], ends[1], self.camera, self.config, others)
            markers = sample_markers(ff, mask, self.flow_config)
            normals = surface_normals(ff, markers)
            marker_axis = normalize(ends[1] - ends[0])
            axis = surface_axis(normals, marker_axis)
            if self.config.limb_filter == "on" and len(markers):
                # Keep the limb's own surface, then take its axis again without the torso's normals.
                points = ff.points[markers[:, 1], markers[:, 0]]
                on_limb, _ = limb_surface(points, normals, axis, self.config.limb_tolerance_m,
                                          self.config.limb_radius_m)
                markers, normals = markers[on_limb], normals[on_limb]
                axis = surface_axis(normals, marker_axis)
            self._samples[key] = (markers, axis)
            keep = self.keyframe[0].index if self.keyframe is not None else None
            while len(self._samples) > self.config.frame_gap + 1 + (keep is not None):
                self._samples.pop(next(k for k in self._samples if k != keep))
        return self._samples[key]

    def _flow(self, ff_a: FlowFrame, ff_b: FlowFrame, ends_a, ends_b, turn_rad: float, others_a, stride: int = 1
              ) -> tuple[Flow3D, np.ndarray, np.ndarray]:
        """Flows of the link's invisible markers from frame a to b, the link's rigid motion T (4x4) and the
        limb axis in frame a."""
        A0, B0 = ends_a
        A1, B1 = ends_b
        pixels, axis = self._sampled(ff_a, ends_a, others_a)
        pixels = pixels[::stride]
        T = link_motion(A0, B0, A1, B1)
        raw = ff_a.points[pixels[:, 1], pixels[:, 0]].astype(np.float64)
        pred = raw
        if self.config.predict_twist and turn_rad and len(raw):
            pred = rotate_about_limb(raw, A0, B0, turn_rad)
        pred = pred @ T[:3, :3].T + T[:3, 3]
        return hch_flow(ff_a, ff_b, pixels, self.camera, self.flow_config, predicted=pred), T, axis

    def update(self, ff: FlowFrame, observations: dict[str, MarkerObservation]) -> TwistEstimate:
        """Estimate the twist increment from the previous frame given to :meth:`update` to this one."""
        c = self.config
        ends = self._ends(observations)
        others = [(np.asarray(observations[a].position, float), np.asarray(observations[b].position, float))
                  for a, b in self.others if a in observations and b in observations
                  and observations[a].tracked and observations[b].tracked]
        prev = self.history[-1] if self.history else None
        self.history.append((ff, ends, self.twist, others))
        nan3 = np.full((3, 3), np.nan)
        if ends is None or prev is None or prev[1] is None:
            # No increment: keep the cumulative twist, let the rate's uncertainty grow; a keyframe lives only
            # through continuous tracking.
            self.rate_var += math.radians(c.rate_change_deg) ** 2
            self.keyframe = None
            self.history[-1] = (ff, ends, self.twist, others)
            origin = ends[1] if ends is not None else np.full(3, np.nan)
            if ends is not None and self.palm is None:
                self.palm = link_frame(*ends)
            return TwistEstimate(self.link.name, 0, float("nan"), math.degrees(self.twist), 0, 0.0, float("nan"),
                                 float("nan"), self.palm if self.palm is not None else nan3, origin)
        ff_prev, ends_prev, _, others_prev = prev
        if self.palm is None:
            self.palm = link_frame(*ends_prev)
        x0 = normalize(ends_prev[1] - ends_prev[0])
        flow, T, axis = self._flow(ff_prev, ff, ends_prev, ends, self.rate if self.have_rate else 0.0, others_prev)
        key_matched = True
        v = flow.valid
        if c.method == "vote":
            rate, stderr, n_used, conf = self._vote(flow, T, ends_prev)
            measured = rate
        else:
            fit = fit_twist(flow.start[v], flow.end[v], axis, c, **_depth_sigmas(flow))
            measured, stderr, n_used = fit.rate_rad, fit.stderr_rad * STDERR_INFLATION, fit.n_flows
            rate = self._smooth(measured, stderr)
            if c.frame_gap > 1 and np.isfinite(rate):
                rate = self._fuse_gap(ff, ends, rate)
            elif c.keyframe_max_deg > 0 and np.isfinite(rate):
                rate, self.twist_var, key_matched = self._fuse_keyframe(ff, ends, rate, stderr, ff_prev.index)
            if np.isfinite(rate) and c.deadband_sigma > 0 and abs(rate) < c.deadband_sigma * stderr:
                rate = 0.0
            conf = 0.0 if not np.isfinite(rate) else fit.inlier_fraction * min(1.0, n_used / 100.0) / (
                1.0 + (math.degrees(stderr) / 0.5) ** 2)
        if np.isfinite(rate):
            self.twist += rate
        self.history[-1] = (ff, ends, self.twist, others)
        if c.keyframe_max_deg > 0 and c.frame_gap <= 1 and c.method == "fit":
            self._renew_keyframe(ff, ends, others, key_matched)
        x1 = normalize(ends[1] - ends[0])
        turn = rate if np.isfinite(rate) else 0.0
        self.palm = axis_angle_matrix(x1, turn) @ minimal_rotation(x0, x1) @ self.palm
        rate_deg = math.degrees(rate) if np.isfinite(rate) else float("nan")
        direction = 0 if not np.isfinite(rate) or abs(rate_deg) < 0.1 else int(np.sign(rate_deg))
        return TwistEstimate(self.link.name, direction, rate_deg, math.degrees(self.twist), int(n_used), float(conf),
                             math.degrees(measured) if np.isfinite(measured) else float("nan"),
                             math.degrees(stderr) if np.isfinite(stderr) else float("nan"), self.palm.copy(), ends[1],
                             flow)

    def _smooth(self, measured: float, stderr: float) -> float:
        """Scalar Kalman filter on the rate (constant-rate model); measurements that disagree with the
        prediction by more than 5 sigma are treated as outliers."""
        if not np.isfinite(measured):
            self.rate_var += math.radians(self.config.rate_change_deg) ** 2
            return float("nan")
        if self.config.smoothing == "none" or not np.isfinite(stderr):
            self.rate, self.have_rate = measured, True
            return measured
        q = math.radians(self.config.rate_change_deg) ** 2
        P = self.rate_var + q
        R = stderr ** 2
        if self.have_rate and abs(measured - self.rate) > 5.0 * math.sqrt(P + R):
            self.rate_var = P
            return self.rate
        gain = P / (P + R)
        self.rate = self.rate + gain * (measured - self.rate) if self.have_rate else measured
        self.rate_var = (1.0 - gain) * P if self.have_rate else R
        self.have_rate = True
        return self.rate

    def _fuse_gap(self, ff: FlowFrame, ends, rate: float) -> float:
        """Average the cumulative twist reached via the previous frame with the one reached by matching
        frame t-k directly; return the increment that lands on the average."""
        k = self.config.frame_gap
        if len(self.history) <= k:
            return rate
        ff_k, ends_k, twist_k, others_k = self.history[0]
        if ends_k is None:
            return rate
        # Every other marker is enough here: the k-frame motion is k times larger than the noise it fights.
        flow, _, axis = self._flow(ff_k, ff, ends_k, ends, rate * k, others_k, stride=2)
        fit = fit_twist(flow.start[flow.valid], flow.end[flow.valid], axis, self.config, **_depth_sigmas(flow))
        if not np.isfinite(fit.rate_rad):
            return rate
        via_gap = twist_k + fit.rate_rad
        via_prev = self.twist + rate
        return 0.5 * (via_gap + via_prev) - self.twist

    def _fuse_keyframe(self, ff: FlowFrame, ends, rate: float, stderr: float, prev_index: int
                       ) -> tuple[float, float, bool]:
        """Fuse the twist reached via the previous frame with the one measured against the keyframe, each
        weighted by its variance. Returns (the increment that lands on the fused twist, the fused twist's
        variance, whether the keyframe could be matched). While a keyframe is kept its errors do not add up:
        a link matched against one frame does not drift."""
        var_prev = self.twist_var + stderr ** 2
        kf = self.keyframe
        if kf is None or kf[0].index == prev_index:
            return rate, var_prev, True
        ff_k, ends_k, twist_k, var_k, others_k = kf
        flow, _, axis = self._flow(ff_k, ff, ends_k, ends, self.twist + rate - twist_k, others_k)
        v = flow.valid
        fit = fit_twist(flow.start[v], flow.end[v], axis, self.config, **_depth_sigmas(flow))
        if not (np.isfinite(fit.rate_rad) and np.isfinite(fit.stderr_rad)):
            return rate, var_prev, False
        var_key = var_k + (fit.stderr_rad * STDERR_INFLATION) ** 2
        via_prev, via_key = self.twist + rate, twist_k + fit.rate_rad
        fused = (via_prev * var_key + via_key * var_prev) / (var_prev + var_key)
        return fused - self.twist, var_prev * var_key / (var_prev + var_key), True

    def _renew_keyframe(self, ff: FlowFrame, ends, others, matched: bool) -> None:
        """This frame becomes the keyframe when there is none, when the keyframe could not be matched, or when
        the link has turned (about its axis or across it) more than ``keyframe_max_deg`` since."""
        limit = math.radians(self.config.keyframe_max_deg)
        kf = self.keyframe
        if kf is None or not matched or abs(self.twist - kf[2]) > limit or _swing(kf[1], ends) > limit:
            self.keyframe = (ff, ends, self.twist, self.twist_var, others)

    def _vote(self, flow: Flow3D, T: np.ndarray, ends_prev) -> tuple[float, float, int, float]:
        v = flow.valid
        if v.sum() < self.config.min_flows:
            return float("nan"), float("nan"), int(v.sum()), 0.0
        L = link_frame(*ends_prev)
        if self.config.remove_link_motion:
            moved = flow.start[v] @ T[:3, :3].T + T[:3, 3]
            residual = (flow.end[v] - moved) @ T[:3, :3]  # back in the previous frame's orientation
        else:
            residual = flow.end[v] - flow.start[v]
        votes = vote(residual @ L, self.config)
        z = votes.counts["+z"] + votes.counts["-z"]
        conf = 0.0 if z == 0 else abs(votes.counts["+y"] - votes.counts["-y"]) / max(
            votes.counts["+y"] + votes.counts["-y"], 1)
        return votes.direction * math.radians(self.config.vote_angle_deg), float("nan"), int(v.sum()), conf


def _swing(ends_a, ends_b) -> float:
    """Angle (radians) between two poses of a link's marker line."""
    cos = normalize(ends_a[1] - ends_a[0]) @ normalize(ends_b[1] - ends_b[0])
    return math.acos(float(np.clip(cos, -1.0, 1.0)))


def surface_axis(normals: np.ndarray, marker_axis: np.ndarray, min_normals: int = 30) -> np.ndarray:
    """The limb's long axis: the direction along which its surface normals (N, 3) do not vary (the smallest
    eigenvector of their covariance: a cylinder's normals are all perpendicular to its axis, a tapered limb's
    all make the same angle with it), with the sign of the marker line.

    Markers sit a few centimetres off the axis at different offsets, so the line through them is tilted by a
    few degrees (4.8-5.6 deg across the image on the benchmark arms), and when the limb swings a twist measured
    about a tilted line picks up a share of the swing. Until session 5 the axis was the principal direction of
    the selected surface points, which tilts with the outline of the selection (the hand, the marker
    exclusions): on the Qualisys walk 2.4 +- 2.8 / 2.6 +- 1.3 deg off across the image (L/R), against 0.8 +- 0.8 /
    -0.3 +- 0.4 from the normals (left arm's 1-s window 5.0 -> 3.4 deg).
    """
    n = normals[np.isfinite(normals).all(axis=1)]
    if len(n) < min_normals:
        return marker_axis
    d = n - n.mean(axis=0)
    axis = np.linalg.eigh(d.T @ d)[1][:, 0]
    if abs(axis @ marker_axis) < np.cos(np.radians(20.0)):  # not a limb along the link: keep the markers
        return marker_axis
    return axis * np.sign(axis @ marker_axis)


def rotate_about_limb(points: np.ndarray, from_pt: np.ndarray, to_pt: np.ndarray, angle: float) -> np.ndarray:
    """Turn (N, 3) limb surface points by ``angle`` about the limb's axis, estimated from the points: parallel
    to the marker line, through their centroid moved away from the camera by pi/4 of the half-width (the
    centroid of the visible half of a cylinder lies that far in front of its axis)."""
    L = link_frame(from_pt, to_pt)
    x, y, z = L[:, 0], L[:, 1], L[:, 2]
    centroid = points.mean(axis=0)
    ys = (points - centroid) @ y
    half_width = 0.5 * float(np.percentile(ys, 95) - np.percentile(ys, 5)) if len(ys) > 4 else 0.03
    centre = centroid + (math.pi / 4.0) * half_width * z
    R = axis_angle_matrix(x, angle)
    return (points - centre) @ R.T + centre


__all__ = ["LinkTwist", "TwistEstimate"]
