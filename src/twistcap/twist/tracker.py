"""Twist of one link through a recording: the stateful part of the twist stage.

Per frame: select the link's surface points in the previous frame, predict where each will be (the link's
rigid motion from its markers, turned by the last measured rate about the limb's axis), match them by HCH,
and fit the twist increment (robust rigid fit, or the paper's vote). The cumulative twist is also measured
against a keyframe, kept while the link turns less than ``keyframe_max_deg`` from it, and the two are fused by
their variances: frame-to-frame errors add up as a random walk, errors against one keyframe do not.

What the surface shows over time is pooled in :class:`LimbModel`: the limb's axis (the direction along which
the surface normals do not vary) and a point on it, each in a frame carried along the marker line, where they
stay put; and the twist's profile along the link (a forearm's skin turns little near the elbow and most near
the wrist), learnt from the fits' slopes. Reported twist is the twist at the link's ``to`` end.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..config import LinkSpec, SessionConfig
from ..flow import hch_flow, sample_markers, surface_normals
from ..flow.hch import FlowFrame, prepare_frame
from ..geometry import axis_angle_matrix, minimal_rotation, normalize
from ..markers import located
from ..types import CameraModel, Flow3D, Frame, MarkerObservation
from .estimate import TwistFit, fit_twist, vote
from .link import link_frame, link_motion
from .select import flow_roi, limb_shell, limb_surface, link_region

STDERR_INFLATION = 1.8  # measured: actual rate errors are ~1.8x the linearised standard error (docs/method.md)
PROFILE_DEAD_ZONE = (0.06, 0.15)  # |beta| below the first reads as a rigid limb, from the second on as measured
PROFILE_PRIOR_FADE_S = 2.0  # the profile's rigid prior fades with this time constant
# Pairs of surface points that measure the normals' noise: apart along the limb by more than an HCH neighbourhood's
# radius (the normals of overlapping neighbourhoods share their noise), within a few millimetres across it (where a
# limb's curvature would turn the normal).
NOISE_PAIR_ALONG_M = (0.010, 0.035)
NOISE_PAIR_ACROSS_M = 0.003
PROFILE_SIGNIFICANCE = (3.0, 6.0)  # the pooled profile slope in standard errors: none below, all from the second
SEARCHED_FAILURES = 2  # failed matches in a row searched at +-10 and +-20 deg/frame too (later ones: no turn only)
DEPTH_MEMORY_RADIUS_M = 0.006  # a start takes the depth correction of the last fit's ends within this distance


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
    profile_beta: float = 0.0  # the profile's shape: twist(f) = twist_deg (1 - beta (1 - f)), f along the link
    link_length_m: float = float("nan")
    axis: np.ndarray | None = None  # (3,) the limb's axis in the previous frame (camera frame)
    votes: dict | None = None  # the paper's six bins (+x .. -z) over the valid flows, in the link frame
    link_frame: np.ndarray | None = None  # (3, 3) columns x_L, y_L, z_L in the previous frame (camera frame)
    profile_rho: float = float("nan")  # the profile slope the rate was carried to the ``to`` end with
    #                                    (LimbModel.rho; NaN: no increment this frame)
    mean_fraction: float = float("nan")  # where along the link the rate's flows lay on average
    settled_rho: float = float("nan")  # the slope once this frame's fit is pooled, without the rigid prior that
    #                                    starts the profile (LimbModel.rho(settled=True); what twist.hindsight uses)


@dataclass
class _Seen:
    """A frame in which the link was tracked (or not: ``ends`` None)."""

    ff: FlowFrame
    ends: tuple[np.ndarray, np.ndarray] | None
    twist: float  # cumulative twist at the ``to`` end, radians
    others: list


@dataclass
class _Keyframe(_Seen):
    variance: float = 0.0  # of ``twist``, radians^2


@dataclass
class _Sample:
    """A frame's invisible markers for this link, and the limb's axis line there."""

    pixels: np.ndarray  # (M, 2) int
    axis: np.ndarray  # (3,) unit
    centre: np.ndarray  # (3,) a point on the axis (NaN if unknown)
    trusted: np.ndarray | None = None  # (M,) bool: on the limb by their normals (the rest by the shell); None: all


def profile_beta(rho: float, mean_fraction: float) -> float:
    """The profile's shape (0 rigid, 1 none at the ``from`` end) for a slope ``rho`` per unit of twist at
    ``mean_fraction`` along the link (:meth:`LimbModel.rho`)."""
    if not (np.isfinite(rho) and np.isfinite(mean_fraction)):
        return 0.0
    beta = float(np.clip(rho / (1.0 + rho * (1.0 - mean_fraction)), -0.5, 1.2))
    # A small beta is not told apart from a rigid limb: depth noise that varies along the limb reads a few
    # hundredths on rigid synthetic forearms (0.02-0.04 with correlated noise). Up to DEAD_ZONE[0] it reads as
    # rigid, fully from DEAD_ZONE[1] on, smoothly in between.
    lo, hi = PROFILE_DEAD_ZONE
    return beta * float(np.clip((abs(beta) - lo) / (hi - lo), 0.0, 1.0))


def mean_share(rho: float, mean_fraction: float) -> float:
    """The twist at ``mean_fraction`` along the link per unit of twist at its ``to`` end, under the profile of
    slope ``rho`` (1 on a rigid limb, and where the fraction is unknown)."""
    if not np.isfinite(mean_fraction):
        return 1.0
    return 1.0 - profile_beta(rho, mean_fraction) * (1.0 - mean_fraction)


class LimbModel:
    """The limb as its surface shows it over time, in a frame F carried along the marker line by minimal
    rotations (the markers sit on the untwisted limb, so the axis and its offset from the markers stay put in F
    while the arm swings).

    Axis: the smallest eigenvector of the surface normals' scatter (each frame centred on its own mean), pooled
    with a time constant ``axis_memory_s``. One frame's normals under a window-matching sensor's correlated depth
    noise put the axis several degrees off (4.8 deg median on the synthetic forearms at 1.2 m, 0.2-0.8 deg with
    noise-free depth), and a twist measured about a tilted axis picks up the arm's swing; pooled, the noise
    averages out. The normals' noise is measured where the limb shows it (:func:`normal_noise`): pairs of surface
    points a little apart along the limb share their true normal, so their normals differ by noise alone.

    Profile: the twist varies along the link as twist(f) = distal (1 - beta (1 - f)) for the fraction f from the
    ``from`` (0) to the ``to`` (1) marker: beta 0 is a rigid limb, 1 a skin whose twist grows from none at the
    elbow. Each profile fit gives the twist at its flows' mean position and a slope; their ratio, pooled over
    ``profile_memory_s``, gives beta (starting from rigid with the weight of ``profile_prior`` good matches, and
    taken in only as far as the pooled slope stands out of the slopes' scatter, PROFILE_SIGNIFICANCE): one
    frame's slope is too noisy to report, the shape of the limb is not."""

    def __init__(self, config) -> None:
        self.config = config
        self.sxx = self.sxy = self.syy = self.n = 0.0  # profile regression of slope on twist
        self.svv = 0.0  # the twists' noise variance, summed as sxx is (errors in the regressor)
        self._profile_time: float | None = None
        self._profile_start: float | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the axis (the frame F cannot be carried across frames where the link was lost); the profile,
        a property of the limb, is kept."""
        self.frame: np.ndarray | None = None  # F (3, 3), columns in the camera frame
        self.line: np.ndarray | None = None
        self.time: float | None = None
        self.scatter = np.zeros((3, 3))
        self.noise_shape = np.zeros((3, 3))  # sum of (I - n n^T): where noise spreads the normals (in F)
        self.offset_sum, self.offset_weight = np.zeros(3), 0.0  # the axis point from the `from` marker, in F
        self._axis_f: np.ndarray | None = None  # the pooled axis in F, solved when first asked for after an add

    def _decay(self, time_s: float, memory_s: float) -> float:
        if self.time is None or memory_s <= 0:
            return 0.0
        return math.exp(-max(time_s - self.time, 0.0) / memory_s)

    def add(self, ends, time_s: float, normals: np.ndarray, centre: np.ndarray | None,
            points: np.ndarray | None = None) -> None:
        """Carry F to this frame's marker line and pool the frame's surface normals (N, 3) and axis point.
        With their surface ``points`` (N, 3) the normals' noise is measured on them (a frame with too few pairs
        to measure it on gives no normals); without, it is taken as the same in every direction."""
        line = normalize(ends[1] - ends[0])
        if self.frame is None:
            self.frame = link_frame(*ends)
        else:
            self.frame = minimal_rotation(self.line, line) @ self.frame
        self.line = line
        good = np.isfinite(normals).all(axis=1)
        if points is not None:
            good &= np.isfinite(points).all(axis=1)
        n = normals[good]
        decay = self._decay(time_s, self.config.axis_memory_s)
        self.scatter *= decay
        self.noise_shape *= decay
        self.offset_sum *= decay
        self.offset_weight *= decay
        pool = self.config.axis != "markers" and len(n) >= 3  # the marker line as the axis: nothing to pool
        noise = normal_noise(points[good], n, line) if pool and points is not None else None
        if pool and (points is None or noise is not None):
            d = (n - n.mean(axis=0)) @ self.frame
            self.scatter += d.T @ d
            nf = n @ self.frame
            self.noise_shape += (len(nf) * np.eye(3) - nf.T @ nf) if noise is None else \
                len(nf) * (self.frame.T @ noise @ self.frame)
        if centre is not None and np.isfinite(centre).all():
            self.offset_sum += (centre - ends[0]) @ self.frame
            self.offset_weight += 1.0
        self.time = time_s
        self._axis_f = None

    def axis(self, marker_axis: np.ndarray, min_normals: float = 30.0) -> np.ndarray:
        """The pooled axis (camera frame), with the sign of the marker line; the marker line while too few
        normals were seen or when the normals do not describe a limb along the link."""
        if self.config.axis == "markers" or self.frame is None:
            return marker_axis
        if self._axis_f is None:
            self._axis_f = self._pooled_axis(min_normals)
        if not np.isfinite(self._axis_f).all():
            return marker_axis
        axis = normalize(self.frame @ self._axis_f)
        if abs(axis @ marker_axis) < math.cos(math.radians(20.0)):
            return marker_axis
        return axis * np.sign(axis @ marker_axis)

    def _pooled_axis(self, min_normals: float) -> np.ndarray:
        """The axis in F (NaN when the normals give none), solved once per frame."""
        nan = np.full(3, np.nan)
        if np.trace(self.scatter) <= 0 or np.linalg.eigvalsh(self.scatter)[1] < 0.02 * min_normals:
            return nan  # too few normals, or spread one way only
        # Noise adds its covariance to the scatter; the visible half of a limb has normals that vary little
        # towards the camera, so a plain eigenvector leans there (3 deg median at 1.2 m with correlated noise).
        # The smallest generalised eigenvector of (scatter, noise shape) does not: for the true axis both grow
        # alike. The noise's shape as measured (normal_noise) rather than the same in every direction of the
        # tangent plane: at 1.8 m the latter left the axis 7-10 deg off (median; 2-3.5 measured, docs/history.md).
        from scipy.linalg import eigh

        try:
            return eigh(self.scatter, self.noise_shape)[1][:, 0]
        except np.linalg.LinAlgError:
            return nan

    def centre(self, from_pt: np.ndarray) -> np.ndarray:
        """A point on the axis (camera frame), NaN while none was found."""
        if self.frame is None or self.offset_weight <= 0:
            return np.full(3, np.nan)
        return from_pt + self.frame @ (self.offset_sum / self.offset_weight)

    # --- profile ---------------------------------------------------------------------------------------
    def add_profile(self, fit: TwistFit, time_s: float) -> None:
        """Pool one fit's (twist at its mean position, slope) pair."""
        if not (np.isfinite(fit.slope_rad) and np.isfinite(fit.rate_rad)):
            return
        last = self._profile_time
        decay = 1.0 if last is None or self.config.profile_memory_s <= 0 else \
            math.exp(-max(time_s - last, 0.0) / self.config.profile_memory_s)
        self._profile_time = time_s
        if self._profile_start is None:
            self._profile_start = time_s
        # Unweighted: under correlated depth noise the fits' own standard errors are optimistic, and the matches
        # that turned most (the keyframe's) weigh most anyway.
        self.sxx = decay * self.sxx + fit.rate_rad ** 2
        self.sxy = decay * self.sxy + fit.rate_rad * fit.slope_rad
        self.syy = decay * self.syy + fit.slope_rad ** 2
        noise = STDERR_INFLATION * fit.stderr_rad if np.isfinite(fit.stderr_rad) else 0.0
        self.svv = decay * self.svv + noise ** 2
        self.n = decay * self.n + 1.0

    def rho(self, settled: bool = False) -> float:
        """The profile's slope per unit of twist at the flows' mean position (0: rigid), as far as the pooled fits
        show it; :func:`profile_beta` turns it into the profile's shape. ``settled``: its size without the rigid
        prior, which only keeps the first seconds' few fits from teaching a shape (whether a profile is there at
        all is judged with the prior either way)."""
        if self.config.profile != "linear" or self.n < 3:
            return 0.0  # (fewer than three fits: no scatter to judge the slope by)
        # Prior: rigid, with the weight of `profile_prior` matches that turned by 5 deg, fading as data come in (a
        # prior that stays shrinks a real profile: 5 % of the slope after 6 s on the synthetic forearms).
        elapsed = 0.0 if self._profile_time is None or self._profile_start is None else \
            self._profile_time - self._profile_start
        prior = self.config.profile_prior * math.radians(5.0) ** 2 * math.exp(-elapsed / PROFILE_PRIOR_FADE_S)
        rho = self.sxy / (self.sxx + prior)
        # A profile counts once the pooled slope stands out of the slopes' own scatter: on a rigid limb, fast
        # motion (the tennis serve) otherwise taught it a shape that was not there (beta up to 0.4).
        scatter = max(self.syy - 2.0 * rho * self.sxy + rho * rho * self.sxx, 0.0) / (self.n - 1.0)
        z = abs(rho) * math.sqrt(self.sxx + prior) / max(math.sqrt(scatter), 1e-12)
        z_lo, z_hi = PROFILE_SIGNIFICANCE
        # The twists are measured with noise, which adds to sxx and shrinks the regression's slope towards
        # rigid: by 30 % where the limb turns by a degree or two (a walk). Their variance taken out (at most half
        # of sxx) undoes that; where it turns by tens of degrees it changes nothing.
        unbiased = self.sxy / (max(self.sxx - self.svv, 0.5 * self.sxx) + (0.0 if settled else prior))
        return unbiased * float(np.clip((z - z_lo) / (z_hi - z_lo), 0.0, 1.0))

    def beta(self, mean_fraction: float) -> float:
        """The profile's shape (0 rigid, 1 none at the ``from`` end), seen from a fit whose flows lie at
        ``mean_fraction`` on average."""
        return profile_beta(self.rho(), mean_fraction)

    def distal(self, fit_rate: float, mean_fraction: float) -> float:
        """The twist at the ``to`` end for a fit's twist at ``mean_fraction``."""
        return fit_rate / mean_share(self.rho(), mean_fraction) if np.isfinite(mean_fraction) else fit_rate


def _depth_sigmas(flow: Flow3D) -> dict:
    """The valid flows' depth standard deviations for fit_twist (none when the flow stage measured none)."""
    if not len(flow.start_sigma_m):
        return {}
    return {"start_sigma": flow.start_sigma_m[flow.valid], "end_sigma": flow.end_sigma_m[flow.valid]}


@dataclass
class _Match:
    """One match of the link's invisible markers from frame a to b, and its fit."""

    flow: Flow3D
    fit: TwistFit
    distal_rad: float  # the fit's twist carried to the ``to`` end by the profile
    motion: np.ndarray  # (4, 4) the link's motion from its markers
    axis: np.ndarray
    start_variance: np.ndarray | None = None  # (valid flows,) the starts' depth variance against a raw depth's


@dataclass(frozen=True)
class _DepthMemory:
    """What a fit said about the depths of one frame: its ends (M, 3) as measured (in a k-d tree, built once: the
    keyframe's memory is asked every frame while it is kept), how far along its ray the fit put each end from its
    measured depth (M,), and the variance of that fitted depth against a raw depth's (M,)."""

    points: cKDTree
    correction: np.ndarray
    variance: np.ndarray


class LinkTwist:
    def __init__(self, link: LinkSpec, session: SessionConfig, camera: CameraModel, *, stereo: bool = False) -> None:
        self.link = link
        self.others = [(o.from_, o.to) for o in session.link if o.name != link.name]
        self.config = session.twist.for_sensor(stereo, refined_positions=session.flow.refine == "lk")
        self.box_config = session.twist  # the colour planes' box, as the session sets it (flow_roi)
        self.flow_config = session.flow
        self.camera = camera
        self.rate = 0.0  # radians per frame at the ``to`` end, filtered
        self.rate_var = (math.radians(10.0)) ** 2  # unknown at first
        self.have_rate = False
        self.failures = 0  # failed matches in a row
        self.twist = 0.0  # radians, cumulative, at the ``to`` end
        self.twist_var = 0.0  # variance of the cumulative twist (keyframe fusion), radians^2
        self.palm: np.ndarray | None = None
        self.history: deque[_Seen] = deque(maxlen=self.config.frame_gap + 1)
        self.keyframe: _Keyframe | None = None
        self.limb = LimbModel(self.config)
        self._samples: dict[int, _Sample] = {}  # frame number -> the link's invisible markers there
        # the depth weights that recent fits' residuals gave (the sensor's and the scene's, kept across losses)
        self._depth_weights: deque[float] = deque(maxlen=self.config.depth_weight_fits - 1)
        self._depth_memory: dict[int, _DepthMemory] = {}  # frame number -> what the fit into it said of its depths

    def _ends(self, observations: dict[str, MarkerObservation]) -> tuple[np.ndarray, np.ndarray] | None:
        a, b = observations.get(self.link.from_), observations.get(self.link.to)
        if a is None or b is None or not (located(a) and located(b)):
            return None
        return np.asarray(a.position, float), np.asarray(b.position, float)

    def _sampled(self, ff: FlowFrame, ends, others) -> _Sample:
        """The link's invisible markers in ``ff`` and the limb's axis line there (memoised: a frame is the start
        of two matches, from the previous frame and from the keyframe). Keyed by frame number: an ``id()`` can be
        reused once a frame is freed. The first time a frame is sampled its normals go into the limb model."""
        key = ff.index
        if key not in self._samples:
            mask = link_region(ff.points, ends[0], ends[1], self.camera, self.config, others)
            markers = sample_markers(ff, mask, self.flow_config)
            normals = surface_normals(ff, markers)
            marker_axis = normalize(ends[1] - ends[0])
            axis = self.limb.axis(marker_axis)
            centre, limb_normals, trusted = None, normals, None
            points = limb_points = ff.points[markers[:, 1], markers[:, 0]].astype(np.float64)
            if len(markers):
                on_limb, centre = limb_surface(points, normals, axis, self.config.limb_tolerance_m,
                                               self.config.limb_radius_m)
                limb_normals, limb_points = normals[on_limb], points[on_limb]  # the axis: the limb's own surface
                if self.config.limb_filter == "on":  # keep the limb's own surface (drops the torso's points)
                    shell = limb_shell(points, axis, centre, on_limb, 0.5 * self.config.limb_tolerance_m)
                    markers, normals, trusted = markers[shell], normals[shell], on_limb[shell]
            self.limb.add(ends, ff.time_s, limb_normals, centre, limb_points)
            self._samples[key] = _Sample(markers, self.limb.axis(marker_axis), self.limb.centre(ends[0]), trusted)
            keep = self.keyframe.ff.index if self.keyframe is not None else None
            while len(self._samples) > self.config.frame_gap + 1 + (keep is not None):
                self._samples.pop(next(k for k in self._samples if k != keep))
        return self._samples[key]

    def _match(self, a: _Seen, ff_b: FlowFrame, ends_b, turn_rad: float, stride: int = 1) -> _Match:
        """Flows of the link's invisible markers from frame a to b (the surface predicted to turn by
        ``turn_rad`` at the ``to`` end), and their fit."""
        (A0, B0), (A1, B1) = a.ends, ends_b
        sample = self._sampled(a.ff, a.ends, a.others)
        pixels = sample.pixels[::stride]
        T = link_motion(A0, B0, A1, B1)
        raw = a.ff.points[pixels[:, 1], pixels[:, 0]].astype(np.float64)
        motion = T
        centre = sample.centre if np.isfinite(sample.centre).all() else _axis_point_guess(raw, A0, B0)
        if self.config.predict_twist and turn_rad and len(raw):
            # The mean turn of the selected surface: the profile's twist at its points' mean position.
            f = _fractions(raw, A0, B0, sample.axis)
            mean_f = float(np.mean(f)) if len(f) else 1.0
            mean_turn = turn_rad * (1.0 - self.limb.beta(mean_f) * (1.0 - mean_f))
            motion = T @ _rotation_about(sample.axis, centre, mean_turn)
        pred = raw @ motion[:3, :3].T + motion[:3, 3]
        flow = hch_flow(a.ff, ff_b, pixels, self.camera, self.flow_config, predicted=pred, motion=motion)
        v = flow.valid
        profile = None
        if self.config.profile == "linear" and v.any():
            profile = (centre, _fractions(flow.start[v], A0, B0, sample.axis))
        start, variance = self._remembered_depths(a.ff.index, flow.start[v])
        trusted = sample.trusted[::stride][v] if sample.trusted is not None else None
        fit = fit_twist(start, flow.end[v], sample.axis, self.config, **_depth_sigmas(flow), profile=profile,
                        recent_depth_weights=tuple(self._depth_weights), start_variance_ratio=variance,
                        trusted=trusted)
        if math.isfinite(fit.depth_weight):
            self._depth_weights.append(fit.depth_weight)
        distal = self.limb.distal(fit.rate_rad, fit.mean_fraction)
        return _Match(flow, fit, distal, T, sample.axis, variance)

    def _remembered_depths(self, index: int, start: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The starts (N, 3) in frame ``index`` moved along their rays by the depth correction that the fit into
        that frame found for its ends nearby (Gaussian-weighted over DEPTH_MEMORY_RADIUS_M), and each start's
        depth variance against a raw depth's (None: no memory of that frame). Neighbouring starts and ends share
        most of their depth error (their plane fits overlap, and a window-matching sensor correlates its errors),
        so the correction carries the earlier frames' depths over to pixels the fit did not see."""
        memory = self._depth_memory.get(index)
        if memory is None or not len(start):
            return start, None
        dist, idx = memory.points.query(start, k=4, distance_upper_bound=DEPTH_MEMORY_RADIUS_M)
        weight = np.where(np.isfinite(dist), np.exp(-2.0 * (dist / DEPTH_MEMORY_RADIUS_M) ** 2), 0.0)
        idx = np.minimum(idx, len(memory.correction) - 1)  # a missing neighbour's index: any, its weight is 0
        total = weight.sum(axis=1)
        near = total > 0
        safe = np.where(near, total, 1.0)
        correction = np.where(near, (weight * memory.correction[idx]).sum(axis=1) / safe, 0.0)
        variance = np.where(near, (weight * memory.variance[idx]).sum(axis=1) / safe, 1.0)
        return start * (1.0 + correction / np.linalg.norm(start, axis=1))[:, None], variance

    def _remember_depths(self, index: int, match: _Match) -> None:
        """Keep what the fit into frame ``index`` said of its ends' depths: each inlier's fitted depth combines its
        start's (variance q) and its end's (1), so its variance is q / (1 + q), floored at 1 / depth_memory_frames
        (the motion carried over is not exact either)."""
        fit = match.fit
        if self.config.depth_memory_frames <= 0 or fit.end_depth_m is None or fit.inliers is None:
            return
        end = match.flow.end[match.flow.valid][fit.inliers]
        q = np.ones(len(fit.inliers)) if match.start_variance is None else match.start_variance
        q = q[fit.inliers]
        self._depth_memory[index] = _DepthMemory(
            cKDTree(end), fit.end_depth_m[fit.inliers] - np.linalg.norm(end, axis=1),
            np.maximum(q / (1.0 + q), 1.0 / self.config.depth_memory_frames))

    def prepare(self, frame: Frame, observations: dict[str, MarkerObservation],
                stereo_q: np.ndarray | None = None) -> FlowFrame:
        """``frame``'s flow planes, converted inside this link's own box only (each link has its own: so that a
        link reads the same in the pipeline's process as in a process of its own)."""
        box = flow_roi(self._ends(observations), self.camera, self.box_config)
        return prepare_frame(frame, self.camera, self.flow_config.hch, box, stereo_q)

    def update(self, ff: FlowFrame, observations: dict[str, MarkerObservation]) -> TwistEstimate:
        """Estimate the twist increment from the previous frame given to :meth:`update` to this one."""
        c = self.config
        ends = self._ends(observations)
        others = [(np.asarray(observations[a].position, float), np.asarray(observations[b].position, float))
                  for a, b in self.others if a in observations and b in observations
                  and located(observations[a]) and located(observations[b])]
        prev = self.history[-1] if self.history else None
        current = _Seen(ff, ends, self.twist, others)
        self.history.append(current)
        nan3 = np.full((3, 3), np.nan)
        if ends is None or prev is None or prev.ends is None:
            # No increment: keep the cumulative twist, let the rate's uncertainty grow; a keyframe and the limb
            # model live only through continuous tracking.
            self.rate_var += math.radians(c.rate_change_deg) ** 2
            self.keyframe = None
            if ends is None:
                self.limb.reset()
            origin = ends[1] if ends is not None else np.full(3, np.nan)
            if ends is not None and self.palm is None:
                self.palm = link_frame(*ends)
            return TwistEstimate(self.link.name, 0, float("nan"), math.degrees(self.twist), 0, 0.0, float("nan"),
                                 float("nan"), self.palm if self.palm is not None else nan3, origin,
                                 proximal_twist_deg=self._proximal_deg(), profile_beta=self.limb.beta(0.5),
                                 link_length_m=_length(ends))
        if self.palm is None:
            self.palm = link_frame(*prev.ends)
        x0 = normalize(prev.ends[1] - prev.ends[0])
        predicted = self.rate if self.have_rate else 0.0
        rho = self.limb.rho()  # what this frame's match carries its twist to the ``to`` end with
        match = self._match(prev, ff, ends, predicted)
        if not np.isfinite(match.fit.rate_rad):
            match = self._search_turns(prev, ff, ends, predicted, match, wide=self.failures < SEARCHED_FAILURES)
        self.failures = 0 if np.isfinite(match.fit.rate_rad) else self.failures + 1
        if np.isfinite(match.fit.rate_rad):
            self._remember_depths(ff.index, match)
        key_matched = True
        if c.method == "vote":
            rate, stderr, n_used, conf = self._vote(match.flow, match.motion, prev.ends)
            measured = rate
        else:
            fit = match.fit
            self.limb.add_profile(fit, ff.time_s)
            measured, stderr, n_used = match.distal_rad, fit.stderr_rad * STDERR_INFLATION, fit.n_flows
            rate = self._smooth(measured, stderr)
            if c.frame_gap > 1 and np.isfinite(rate):
                rate = self._fuse_gap(ff, ends, rate)
            elif c.keyframe_max_deg > 0 and np.isfinite(rate):
                rate, self.twist_var, key_matched = self._fuse_keyframe(ff, ends, rate, stderr, prev.ff.index)
            if np.isfinite(rate) and c.deadband_sigma > 0 and abs(rate) < c.deadband_sigma * stderr:
                rate = 0.0
            conf = 0.0 if not np.isfinite(rate) else fit.inlier_fraction * min(1.0, n_used / 100.0) / (
                1.0 + (math.degrees(stderr) / 0.5) ** 2)
        if np.isfinite(rate):
            self.twist += rate
        current.twist = self.twist
        if c.keyframe_max_deg > 0 and c.frame_gap <= 1 and c.method == "fit":
            self._renew_keyframe(current, key_matched)
        keep = {ff.index} | ({self.keyframe.ff.index} if self.keyframe is not None else set())
        for index in [i for i in self._depth_memory if i not in keep]:
            del self._depth_memory[index]
        x1 = normalize(ends[1] - ends[0])
        turn = rate if np.isfinite(rate) else 0.0
        self.palm = axis_angle_matrix(x1, turn) @ minimal_rotation(x0, x1) @ self.palm
        rate_deg = math.degrees(rate) if np.isfinite(rate) else float("nan")
        direction = 0 if not np.isfinite(rate) or abs(rate_deg) < 0.1 else int(np.sign(rate_deg))
        kept = np.zeros(len(match.flow), dtype=bool)
        if match.fit.inliers is not None:
            kept[np.nonzero(match.flow.valid)[0][match.fit.inliers]] = True
        L, residual = self._local_flows(match.flow, match.motion, prev.ends)
        votes = vote(residual, self.config).counts if len(residual) else None
        return TwistEstimate(self.link.name, direction, rate_deg, math.degrees(self.twist), int(n_used), float(conf),
                             math.degrees(measured) if np.isfinite(measured) else float("nan"),
                             math.degrees(stderr) if np.isfinite(stderr) else float("nan"), self.palm.copy(), ends[1],
                             match.flow, kept, self._proximal_deg(), self.limb.beta(match.fit.mean_fraction),
                             _length(ends), match.axis, votes, L, profile_rho=rho,
                             mean_fraction=float(match.fit.mean_fraction), settled_rho=self.limb.rho(settled=True))

    def _search_turns(self, prev: _Seen, ff: FlowFrame, ends, predicted: float, failed: _Match, *,
                      wide: bool) -> _Match:
        """A match that failed, tried again around other turns: none (the prediction is the last measured rate,
        so once the limb has slowed or turned back a search around it finds nothing), then +-10 and +-20 deg per
        frame (a fast twist when the link is first seen or seen again). The one with the most accepted flows.
        The +-10 and +-20 deg turns only when ``wide`` (the first :data:`SEARCHED_FAILURES` failures in a row):
        a limb seen end-on fails for many frames, and six matches a frame would then cost 40 % more for nothing."""
        best = failed
        for turn_deg in (0.0, 10.0, -10.0, 20.0, -20.0) if wide else (0.0,):
            turn = math.radians(turn_deg)
            if turn == predicted:
                continue
            match = self._match(prev, ff, ends, turn)
            if np.isfinite(match.fit.rate_rad) and (not np.isfinite(best.fit.rate_rad)
                                                     or match.fit.n_flows > best.fit.n_flows):
                best = match
            if turn_deg == 0.0 and np.isfinite(best.fit.rate_rad):
                break  # no turn is the likeliest: keep it when it works
        return best

    def _proximal_deg(self) -> float:
        """The cumulative twist at the ``from`` end under the profile learnt so far."""
        return math.degrees(self.twist) * (1.0 - self.limb.beta(0.5)) if self.config.profile == "linear" else \
            math.degrees(self.twist)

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
        old = self.history[0]
        if old.ends is None:
            return rate
        # Every other marker is enough here: the k-frame motion is k times larger than the noise it fights.
        match = self._match(old, ff, ends, rate * k, stride=2)
        if not np.isfinite(match.distal_rad):
            return rate
        via_gap = old.twist + match.distal_rad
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
        if kf is None or kf.ff.index == prev_index:
            return rate, var_prev, True
        match = self._match(kf, ff, ends, self.twist + rate - kf.twist)
        fit = match.fit
        if not (np.isfinite(match.distal_rad) and np.isfinite(fit.stderr_rad)):
            return rate, var_prev, False
        self.limb.add_profile(fit, ff.time_s)
        scale = match.distal_rad / fit.rate_rad if fit.rate_rad else 1.0
        var_key = kf.variance + (fit.stderr_rad * abs(scale) * STDERR_INFLATION) ** 2
        via_prev, via_key = self.twist + rate, kf.twist + match.distal_rad
        fused = (via_prev * var_key + via_key * var_prev) / (var_prev + var_key)
        return fused - self.twist, var_prev * var_key / (var_prev + var_key), True

    def _renew_keyframe(self, current: _Seen, matched: bool) -> None:
        """This frame becomes the keyframe when there is none, when the keyframe could not be matched, or when
        the link has turned (about its axis or across it) more than ``keyframe_max_deg`` since."""
        limit = math.radians(self.config.keyframe_max_deg)
        kf = self.keyframe
        if kf is None or not matched or abs(self.twist - kf.twist) > limit or _swing(kf.ends, current.ends) > limit:
            self.keyframe = _Keyframe(current.ff, current.ends, self.twist, current.others, self.twist_var)

    def _local_flows(self, flow: Flow3D, T: np.ndarray, ends_prev) -> tuple[np.ndarray, np.ndarray]:
        """The link frame of the previous pose, and the valid flows in it (the link's own motion removed when
        the configuration says so): what the paper's six bins count."""
        v = flow.valid
        L = link_frame(*ends_prev)
        if self.config.remove_link_motion:
            moved = flow.start[v] @ T[:3, :3].T + T[:3, 3]
            residual = (flow.end[v] - moved) @ T[:3, :3]  # back in the previous frame's orientation
        else:
            residual = flow.end[v] - flow.start[v]
        return L, residual @ L

    def _vote(self, flow: Flow3D, T: np.ndarray, ends_prev) -> tuple[float, float, int, float]:
        v = flow.valid
        if v.sum() < self.config.min_flows:
            return float("nan"), float("nan"), int(v.sum()), 0.0
        votes = vote(self._local_flows(flow, T, ends_prev)[1], self.config)
        conf = 0.0 if votes.counts["+z"] + votes.counts["-z"] == 0 else abs(votes.counts["+y"] - votes.counts["-y"]) / \
            max(votes.counts["+y"] + votes.counts["-y"], 1)
        return votes.direction * math.radians(self.config.vote_angle_deg), float("nan"), int(v.sum()), conf


def _length(ends) -> float:
    return float(np.linalg.norm(ends[1] - ends[0])) if ends is not None else float("nan")


def _swing(ends_a, ends_b) -> float:
    """Angle (radians) between two poses of a link's marker line."""
    cos = normalize(ends_a[1] - ends_a[0]) @ normalize(ends_b[1] - ends_b[0])
    return math.acos(float(np.clip(cos, -1.0, 1.0)))


def normal_noise(points: np.ndarray, normals: np.ndarray, line: np.ndarray,
                 along_m: tuple[float, float] = NOISE_PAIR_ALONG_M, across_m: float = NOISE_PAIR_ACROSS_M,
                 min_pairs: int = 10) -> np.ndarray | None:
    """The covariance (3, 3) of a surface normal's noise, from pairs of surface ``points`` (N, 3) that lie
    ``along_m`` apart along the limb (unit ``line``) and at most ``across_m`` across it. A limb's section changes
    slowly along it (a cylinder's, or a tapered one's, not at all), so the two normals of a pair differ by their
    noise: half the mean outer product of the differences. None when fewer than ``min_pairs`` pairs are found.
    Pairs from one frame: a window-matching sensor's noise changes from frame to frame and with the distance."""
    tree = cKDTree(points)
    pairs = tree.query_pairs(along_m[1], output_type="ndarray")
    if not len(pairs):
        return None
    d = points[pairs[:, 1]] - points[pairs[:, 0]]
    along = d @ line
    across = np.linalg.norm(d - along[:, None] * line, axis=1)
    ok = (np.abs(along) >= along_m[0]) & (across <= across_m)
    if ok.sum() < min_pairs:
        return None
    e = normals[pairs[ok, 1]] - normals[pairs[ok, 0]]
    return 0.5 * e.T @ e / ok.sum() + 1e-9 * np.eye(3)


def _fractions(points: np.ndarray, from_pt: np.ndarray, to_pt: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Each point's position along the link, 0 at the ``from`` marker and 1 at the ``to`` marker, measured along
    the limb's axis (the markers sit off the axis, at the same position along it as their joints)."""
    span = float((to_pt - from_pt) @ axis)
    return (points - from_pt) @ axis / span if abs(span) > 1e-6 else np.full(len(points), 0.5)


def _axis_point_guess(points: np.ndarray, from_pt: np.ndarray, to_pt: np.ndarray) -> np.ndarray:
    """A point on a limb's axis from its visible surface points (N, 3): their centroid moved away from the camera
    by pi/4 of the half-width (the centroid of the visible half of a cylinder lies that far in front of its
    axis)."""
    L = link_frame(from_pt, to_pt)
    centroid = points.mean(axis=0) if len(points) else 0.5 * (from_pt + to_pt)
    ys = (points - centroid) @ L[:, 1]
    half_width = 0.5 * float(np.percentile(ys, 95) - np.percentile(ys, 5)) if len(ys) > 4 else 0.03
    return centroid + (math.pi / 4.0) * half_width * L[:, 2]


def _rotation_about(axis: np.ndarray, centre: np.ndarray, angle: float) -> np.ndarray:
    """4x4 rotation by ``angle`` about the line through ``centre`` along unit ``axis``."""
    R = axis_angle_matrix(axis, angle)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, centre - R @ centre
    return out


def surface_axis(normals: np.ndarray, marker_axis: np.ndarray, min_normals: int = 30) -> np.ndarray:
    """One frame's estimate of the limb's long axis: the direction along which its surface normals (N, 3) do not
    vary (the smallest eigenvector of their covariance: a cylinder's normals are all perpendicular to its axis,
    a tapered limb's all make the same angle with it), with the sign of the marker line. :class:`LimbModel`
    pools the same statistic over time."""
    n = normals[np.isfinite(normals).all(axis=1)]
    if len(n) < min_normals:
        return marker_axis
    d = n - n.mean(axis=0)
    axis = np.linalg.eigh(d.T @ d)[1][:, 0]
    if abs(axis @ marker_axis) < np.cos(np.radians(20.0)):  # not a limb along the link: keep the markers
        return marker_axis
    return axis * np.sign(axis @ marker_axis)


__all__ = ["LimbModel", "LinkTwist", "TwistEstimate", "surface_axis"]
