"""Configuration: TOML files loaded into frozen dataclasses, one per stage. Unknown keys are errors.

The marker/run configuration (``markers.toml``) looks like::

    marker_radius_m = 0.02
    [tracker]                 # optional, see TrackerConfig
    [[marker]]
    name = "R_WRIST"
    hsv_low = [17, 130, 60]
    hsv_high = [37, 255, 255]
    [[link]]
    name = "R_FOREARM"
    from = "R_ELBOW"
    to = "R_WRIST"
    twist = true
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from ._configload import from_dict, to_dict, to_toml
from .errors import InputError

# --- markers, links and the tracker ---------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerSpec:
    """One colour marker: OpenCV HSV range (H 0..179, S and V 0..255; low H > high H wraps through red)."""

    name: str
    hsv_low: tuple[int, int, int]
    hsv_high: tuple[int, int, int]
    initial_px: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not self.name:
            raise InputError("marker name must not be empty")
        for label, value, top in (("H", 0, 179), ("S", 1, 255), ("V", 2, 255)):
            for which, rng in (("hsv_low", self.hsv_low), ("hsv_high", self.hsv_high)):
                if not 0 <= rng[value] <= top:
                    raise InputError(f"marker {self.name}: {which} {label} = {rng[value]} outside 0..{top}")
        for label, i in (("S", 1), ("V", 2)):
            if self.hsv_low[i] > self.hsv_high[i]:
                raise InputError(f"marker {self.name}: empty {label} range "
                                 f"({self.hsv_low[i]} > {self.hsv_high[i]}); only hue may wrap")
        if self.hsv_low[0] == (self.hsv_high[0] + 1) % 180:
            raise InputError(f"marker {self.name}: hue range covers every hue; narrow it")

    @property
    def hue_wraps(self) -> bool:
        return self.hsv_low[0] > self.hsv_high[0]


@dataclass(frozen=True)
class LinkSpec:
    """A segment between two markers; ``twist = true`` measures rotation about it."""

    name: str
    from_: str = field(metadata={"key": "from"})
    to: str
    twist: bool = False


@dataclass(frozen=True)
class TrackerConfig:
    """Search windows, prediction, adaptive thresholds and centroid options of the marker tracker."""

    min_px: int = 8  # smallest blob accepted as a marker
    window_radius_factor: float = 1.6  # window half-size = factor * apparent radius + speed + margin
    window_margin_px: int = 5
    speed_factor: float = 1.0  # extra half-size per pixel/frame of predicted motion
    lost_growth_px: int = 30  # half-size added per frame lost (up to the whole image)
    alpha: float = 1.0  # alpha-beta filter gains (image and 3D)
    beta: float = 0.6
    depth_gate_m: float = 0.25  # reject blobs this far in depth from the 3D prediction
    depth_outlier_m: float = 0.03  # reject blob points this far from the median depth
    adapt_rate: float = 0.5  # re-centre the HSV range this fraction of the way to the blob mean
    adapt_max_shift: tuple[int, int, int] = (6, 50, 70)  # bound on the drift of the range centre (H, S, V)
    init_max_distance_px: float = 60.0  # initial_px hint: nearest blob within this distance
    full_frame: bool = False  # baseline: threshold and label the whole image, no prediction
    filter_depth: bool = True  # filter each marker's distance along its ray over time (markers.smoothing)
    full_search_after: int = 3  # a marker lost this many frames is searched for in the whole image again

    def __post_init__(self) -> None:
        check_positive(self, "min_px", "window_radius_factor", "depth_outlier_m", "init_max_distance_px")
        if not 0 <= self.adapt_rate <= 1:
            raise InputError(f"tracker.adapt_rate: must be within 0..1, got {self.adapt_rate}")
        if not (0 < self.alpha <= 1 and 0 <= self.beta <= 2):
            raise InputError("tracker.alpha must be in (0, 1] and tracker.beta in [0, 2]")


def check_positive(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise InputError(f"{name}: must be positive, got {value!r}")


# --- invisible markers: HCH features and 3D flow ---------------------------------------------------------


@dataclass(frozen=True)
class HCHConfig:
    """Height-colour histogram of a surface point's neighbourhood (see twistcap.flow.hch)."""

    radius_m: float = 0.012  # neighbourhood N(p): valid points within this 3D distance of p
    rings: int = 2  # radial rings of equal area, each with its own histograms
    height_bins: int = 5
    height_range_m: float = 0.003  # heights above the tangent plane, clipped to +- this
    color_space: Literal["lab", "hsv"] = "lab"  # lab: relative L, a*, b*; hsv: relative V, hue, saturation
    lightness_bins: int = 6
    lightness_range: float = 0.45  # relative lightness L / mean(L over N(p)) in 1 +- this
    chroma_bins: int = 4  # per chromatic channel (a*, b*) or hue / saturation
    chroma_range: float = 24.0  # a*, b* within 128 +- this (OpenCV 8-bit Lab); hsv: saturation 0..this*4
    height_weight: float = 0.5  # weight of the height histograms against the colour histograms
    distance: Literal["chi2", "bhattacharyya", "intersection"] = "chi2"
    min_points: int = 12  # fewer valid neighbours: no descriptor

    def __post_init__(self) -> None:
        check_positive(self, "radius_m", "rings", "height_bins", "height_range_m", "lightness_bins", "lightness_range",
                  "chroma_bins", "chroma_range", "min_points")
        if self.rings > 4:
            raise InputError(f"flow.hch.rings: at most 4, got {self.rings}")
        if not 0 <= self.height_weight <= 10:
            raise InputError(f"flow.hch.height_weight: must be within 0..10, got {self.height_weight}")


@dataclass(frozen=True)
class FlowConfig:
    """Sampling of invisible markers and their matching between frames."""

    hch: HCHConfig = field(default_factory=HCHConfig)
    spacing_px: int = 3  # minimum distance between invisible markers
    max_markers: int = 300  # per region (link)
    texture_quality: float = 0.02  # keep points whose texture score reaches this fraction of the best
    min_texture: float = 0.3  # ... and at least this much (1 = "just enough", flow.sample.texture_score)
    shape_weight: float = 0.0  # weight of surface relief in the sampling score (plain sleeves: try 1.0)
    search_radius_m: float = 0.012  # candidates within this 3D distance of the predicted position
    coarse_step_px: int = 2  # grid step of the first search pass (then 1-pixel refinement)
    ratio: float = 0.92  # HCH-only matches: best < ratio * runner-up away from the best
    max_distance: float = 0.6  # reject matches whose histogram distance exceeds this
    fb_tolerance_px: float = 1.0  # HCH-only matches: search back must return within this (0 disables)
    refine: Literal["lk", "parabola", "none"] = "lk"  # below the grid: Lucas-Kanade, or the distance parabola
    hch_fallback: bool = False  # refine = lk: points Lucas-Kanade cannot refine fall back to HCH alone
    lk_fb_tolerance_px: float = 0.8  # Lucas-Kanade refinement: forward-backward error allowed
    lk_fb_average: Literal["auto", "on", "off"] = "auto"  # the end moved back by half the forward-backward error,
    #                   averaging the two runs' errors (method.md); auto: on for RGB-D, off on stereo
    lk_back_check: Literal["masked", "pyramid"] = "masked"  # the backward run: the same masked Lucas-Kanade
    #                                 (from the predicted motion), or OpenCV's pyramidal one (from zero motion)
    lk_max_shift_px: float = 4.0  # Lucas-Kanade may move the HCH match at most this far
    lk_half_window_px: int = 6  # Lucas-Kanade window half size; 0: the HCH radius at the surface's depth
    lk_min_eigenvalue: float = 0.5  # smaller eigenvalue of the window's gradient matrix (grey levels^2/px^2):
    #                                 windows without 2D texture are not refined
    coherence_px: float = 1.5  # reject image motions this far from their neighbours' median (0: off)
    coherence_neighbours: int = 8
    lk_mask: Literal["auto", "surface", "symmetric"] = "auto"  # Lucas-Kanade window: same-surface pixels, and
    #                   (symmetric) their mirror images too (flow/lk.py); auto: symmetric on RGB-D, surface on stereo
    lk_warp: bool = True  # Lucas-Kanade windows follow the predicted motion of the surface across them
    lk_warp_radius_m: float = 0.024  # ... lifted onto the surface fitted within this radius of their centre (twice
    #                   the HCH radius: a 12 mm neighbourhood holds one or two of a window-matching sensor's
    #                   independent depth errors, too few for the surface's shape; docs/method.md)
    lk_gain: bool = True  # ... and compare contrast-normalised windows (shading changes as a limb turns)
    lk_depth_jump_m: float = 0.0  # no Lucas-Kanade where its window spans a larger depth range (0: always)
    stereo_lk_half_window_px: int = 4  # stereo: slanted-window disparity refinement at the flow ends ...
    stereo_lk_depth_tol_m: float = 0.02  # ... over window pixels within this depth of the centre's

    def __post_init__(self) -> None:
        check_positive(self, "spacing_px", "max_markers", "search_radius_m", "coarse_step_px",
                  "stereo_lk_half_window_px", "stereo_lk_depth_tol_m", "lk_warp_radius_m")
        if not 0 < self.ratio <= 1:
            raise InputError(f"flow.ratio: must be in (0, 1], got {self.ratio}")

    def lk_fb_average_for(self, stereo: bool) -> bool:
        """``lk_fb_average`` made concrete: "auto" averages on RGB-D and not on stereo (measured, stereo's right
        forearm at 1 Hz then read 0.967 against 0.973, docs/history.md 2026-12-17)."""
        return self.lk_fb_average == "on" or (self.lk_fb_average == "auto" and not stereo)

    def lk_mask_for(self, stereo: bool) -> str:
        """``lk_mask`` made concrete: "auto" is symmetric on RGB-D and the plain surface mask on stereo (measured,
        On stereo the symmetric mask made the left arm's rate worse on every motion, 0.53/0.64/0.35 ->
        0.55/0.70/0.39 deg/frame, and helped the right arm at 1 Hz only; the depth maps' holes leave fewer
        mirrored pairs)."""
        return self.lk_mask if self.lk_mask != "auto" else ("surface" if stereo else "symmetric")


# --- stereo ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StereoConfig:
    """Disparity from a rectified pair: OpenCV's semi-global block matching (``[stereo]`` in markers.toml)."""

    min_disparity: int = 16  # pixels; with num_disparities 64 at f 525 px and B 0.12 m: 0.8 - 3.9 m
    num_disparities: int = 64  # multiple of 16
    block_size: int = 5  # odd
    mode: Literal["sgbm", "sgbm_3way", "hh", "hh4"] = "sgbm_3way"
    p1_factor: int = 8  # P1 = factor * channels * block_size^2 (smoothness, small disparity changes)
    p2_factor: int = 32  # P2 = factor * channels * block_size^2 (large changes)
    disp12_max_diff: int = 1  # left-right consistency check: largest allowed difference (pixels; < 0 off)
    uniqueness_ratio: int = 10  # percent
    speckle_window_size: int = 100  # speckle filter: largest blob (pixels) of disparity to remove (0 off)
    speckle_range: int = 2  # ... whose disparities vary by at most this (pixels)
    pre_filter_cap: int = 63
    alpha: float = 0.0  # rectification: 0 = only valid pixels, 1 = keep all source pixels

    def __post_init__(self) -> None:
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise InputError(f"stereo.num_disparities: must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise InputError(f"stereo.block_size: must be odd and positive, got {self.block_size}")


def load_stereo_config(path: str | Path) -> StereoConfig:
    """The ``[stereo]`` table of a TOML file (a markers.toml or a file of its own)."""
    data = load_toml(path)
    return from_dict(StereoConfig, data.get("stereo", {}), f"{path}: stereo")


# --- twist ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TwistConfig:
    """Flow selection around a link and the two twist estimators (see twistcap.twist)."""

    method: Literal["fit", "vote"] = "fit"
    axis_distance_m: float = 0.1  # flows starting within this distance of the marker line
    region_radius_factor: float = 0.5  # ... and inside the sphere of this radius (x link length) about its middle
    along_range: tuple[float, float] = (0.15, 0.95)  # ... and between these fractions of the link along it
    marker_exclusion_m: float = 0.045  # ... and not this close to the link's markers
    max_behind_m: float = 0.085  # ... at most this far behind the marker line: the limb's axis lies ~6 cm
    #                              behind markers of 2 cm radius, its silhouette no farther (torso, background)
    max_in_front_m: float = 0.015  # ... at most this far in front of it (another limb passing in front)
    max_lateral_m: float = 0.055  # ... and at most this far to either side of it (a limb radius and a margin)
    max_lateral_filtered_m: float = 0.08  # ... or this far with the limb filter on (it removes what a wider box
    #                     lets in; the markers sit on the limb's flank when the arm turns away from the camera)
    limb_filter: Literal["auto", "on", "off"] = "auto"  # ... and only points whose normal lines pass within
    #                     limb_tolerance_m of a common limb axis at the limb's radius, and the points on the shell
    #                     they draw about it (twist.select.limb_surface, limb_shell: drops the torso beside or in
    #                     front of a forearm); auto: on for RGB-D, off on stereo (its normals are too noisy)
    limb_tolerance_m: float = 0.010
    limb_radius_m: tuple[float, float] = (0.015, 0.075)  # ... at a distance in this range behind the surface
    min_flows: int = 40  # fewer accepted flows: the rate is not estimated (20-39 flows on the tennis serve:
    #                     rate errors 2-3x those of the frames with more; docs/benchmarks.md)
    min_trusted_flows: int = 20  # ... of which at least this many on the limb by their normals (the limb filter's
    #                     trusted flows, which RANSAC draws its motions from)
    inlier_m: float = 0.002  # rigid-fit residual floor for inliers (metres)
    inlier_sigma: float = 2.5  # ... or this many robust standard deviations, if larger
    fit_space: Literal["auto", "3d", "joint"] = "auto"  # rigid fit of the flows: 3D Kabsch, or joint with
    #                     the start depths as unknowns and the depths weighted (twist.estimate); auto: joint
    depth_weight: float = -1.0  # joint: weight of depths against image positions; < 0: from the residuals
    depth_weight_fits: int = 30  # ... of this link's last this many fits (the median; 1: each fit its own)
    depth_memory_frames: int = 4  # joint: a start's depth also from the previous frames (the last fit's ends,
    #                     carried to the start pixels), its noise averaged over up to this many frames; 0: off
    predict_twist: bool = True  # search around points turned by the last measured rate (failed: other turns)
    frame_gap: int = 1  # > 1: match frame t also against t-k and average, in place of the keyframes
    keyframe_max_deg: float = 15.0  # match frame t also against a kept keyframe and fuse the two by their
    #                     variances; a new keyframe once the link has turned (about its axis or across it) more
    #                     than this since. 0: off. Without twist the fused twist then does not drift.
    profile: Literal["linear", "rigid"] = "linear"  # twist along the link: linear (learnt over time from the
    #                     flows; a forearm's skin turns more at the wrist than at the elbow), or rigid throughout
    profile_memory_s: float = 20.0  # the profile's shape is a running estimate over about this long
    profile_prior: float = 3.0  # ... that starts rigid, with the weight of this many matches of 5 deg (10 held
    #                     a profile's first 2 s low at 1.8 m; rigid limbs stay rigid by the significance test,
    #                     docs/history.md)
    axis: Literal["auto", "surface", "markers"] = "auto"  # the limb's axis: from its surface normals pooled over
    #                     time, or the marker line; auto: surface on RGB-D, markers on stereo (whose normals are off)
    axis_memory_s: float = 0.5  # the limb's axis pools the surface normals of about this long (time constant)
    smoothing: Literal["none", "kalman"] = "none"  # kalman: see rate_change_deg (tried; not better here)
    rate_change_deg: float = 1.0  # Kalman process noise: expected change of the rate per frame (deg/frame)
    deadband_sigma: float = 0.0  # |rate| below this many standard errors reads as no twist (0: off)
    remove_link_motion: bool = True  # vote: False = the paper's raw local-frame flows
    vote_threshold_m: float = 0.0008  # vote: component magnitude that casts a vote
    vote_min_ratio: float = 0.1  # vote: smaller z bin at least this fraction of the larger
    vote_angle_deg: float = 3.0  # vote: rotation credited per frame (the paper's constant)

    def __post_init__(self) -> None:
        check_positive(self, "axis_distance_m", "region_radius_factor", "min_flows", "min_trusted_flows", "inlier_m",
                       "vote_threshold_m", "max_lateral_m", "max_lateral_filtered_m", "limb_tolerance_m")
        if self.frame_gap < 1:
            raise InputError(f"twist.frame_gap: must be 1 (off) or more, got {self.frame_gap}")
        if self.frame_gap > 10:
            raise InputError(f"twist.frame_gap: at most 10, got {self.frame_gap}")
        if not 1 <= self.depth_weight_fits <= 1000:
            raise InputError(f"twist.depth_weight_fits: must be from 1 to 1000, got {self.depth_weight_fits}")
        if not 0 <= self.depth_memory_frames <= 100:
            raise InputError(f"twist.depth_memory_frames: must be from 0 (off) to 100, got {self.depth_memory_frames}")
        if not 0 < self.limb_radius_m[0] < self.limb_radius_m[1]:
            raise InputError(f"twist.limb_radius_m: need 0 < min < max, got {list(self.limb_radius_m)}")
        if not 0 <= self.keyframe_max_deg <= 90:
            raise InputError(f"twist.keyframe_max_deg: must be 0 (off) to 90, got {self.keyframe_max_deg}")
        for name in ("profile_memory_s", "profile_prior", "axis_memory_s"):
            if not getattr(self, name) >= 0:
                raise InputError(f"twist.{name}: must be zero or positive, got {getattr(self, name)!r}")

    def for_sensor(self, stereo: bool, refined_positions: bool = True) -> "TwistConfig":
        """The settings left to the sensor ("auto") made concrete: the joint fit on both sensors when the flows'
        image positions are refined below the pixel (``flow.refine = "lk"``), else the 3D fit. Measured on the
        synthetic arms: on stereo the joint fit beats the 3D one by far (rate RMSE 1.8 -> 0.7 deg/frame, session
        2); on RGB-D it drifted without keyframes (3 s without twist: 4.1 deg against 2.0), and with keyframes
        and symmetric Lucas-Kanade windows it is the better one there too (docs/history.md). It
        leans on the image positions, so with HCH-only flows (three times less precise) it is worse (plain
        sleeve, HCH only: R 14.3 deg/frame against 7.0). The limb filter is on for RGB-D (tennis serve
        1.01/0.79 -> 0.41/0.40 deg/frame, with the wider box and min_flows 40) and off on stereo, whose noisier
        normals cost it good points (1 Hz 0.65/1.25 -> 0.86/1.33, docs/history.md)."""
        resolved = self
        if self.fit_space == "auto":
            resolved = replace(resolved, fit_space="joint" if refined_positions else "3d")
        if self.limb_filter == "auto":
            resolved = replace(resolved, limb_filter="off" if stereo else "on")
        if self.axis == "auto":
            resolved = replace(resolved, axis="markers" if stereo else "surface")
        return resolved


@dataclass(frozen=True)
class SessionConfig:
    """``markers.toml``: markers, links and the per-stage settings (each table optional)."""

    marker: tuple[MarkerSpec, ...]
    link: tuple[LinkSpec, ...] = ()
    marker_radius_m: float | None = None
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    twist: TwistConfig = field(default_factory=TwistConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)

    def __post_init__(self) -> None:
        if not self.marker:
            raise InputError("at least one [[marker]] is needed")
        names = [m.name for m in self.marker]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise InputError(f"marker {dupes[0]!r} is defined twice")
        if self.marker_radius_m is not None and not 0 < self.marker_radius_m < 0.5:
            raise InputError(f"marker_radius_m: must be between 0 and 0.5 m, got {self.marker_radius_m}")
        links = [link.name for link in self.link]
        for link in self.link:
            if links.count(link.name) > 1:
                raise InputError(f"link {link.name!r} is defined twice")
            for end in (link.from_, link.to):
                if end not in names:
                    raise InputError(f"link {link.name}: unknown marker {end!r} (markers: {', '.join(names)})")
            if link.from_ == link.to:
                raise InputError(f"link {link.name}: from and to are the same marker")

    @property
    def marker_names(self) -> list[str]:
        return [m.name for m in self.marker]

    @property
    def twist_links(self) -> list[LinkSpec]:
        return [link for link in self.link if link.twist]


def apply_overrides(data: dict, overrides: dict) -> dict:
    """Set dotted keys (``"twist.method"``) of a TOML dict; None values are skipped."""
    for key, value in overrides.items():
        if value is None:
            continue
        target = data
        parts = key.split(".")
        for part in parts[:-1]:
            target = target.setdefault(part, {})
        target[parts[-1]] = value
    return data


def load_session_config(path: str | Path, **overrides) -> SessionConfig:
    """Load ``markers.toml``, then keyword overrides (dotted names); errors name the file and the key."""
    data = apply_overrides(load_toml(path), overrides)
    if "marker" not in data:
        raise InputError(f"{path}: no [[marker]] table")
    return from_dict(SessionConfig, data, f"{path}:")


def load_toml(path: str | Path) -> dict:
    """Read a TOML file; a missing or malformed file is an :class:`InputError` naming it."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise InputError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: malformed TOML ({exc})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text (TOML files are UTF-8)") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a config file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read config ({exc.strerror})") from None


__all__ = ["FlowConfig", "HCHConfig", "LinkSpec", "MarkerSpec", "SessionConfig", "StereoConfig", "TrackerConfig",
           "TwistConfig", "load_session_config", "load_stereo_config", "load_toml", "to_dict", "to_toml"]
