"""Arm motion for the synthetic scenes: joint centres and the forearm's material reference per frame.

Three sources give the same :class:`SceneMotion`: a parametric model, a CSV of joint centres and twist,
and real optical motion capture (C3D). All positions are metres in the (left) camera frame.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import axis_angle_matrix, normalize, transport, twist_increments

SIDES = ("R", "L")


@dataclass(frozen=True, eq=False)
class ArmTrajectory:
    """One arm over T frames.

    Attributes
    ----------
    side : str
        "R" or "L" (the subject's side).
    shoulder, elbow, wrist : (T, 3)
        Joint centres, metres, camera frame.
    forearm_reference : (T, 3)
        Unit material direction of the forearm, perpendicular to elbow -> wrist (where the radius is
        relative to the ulna); its turning about the axis is the twist.
    """

    side: str
    shoulder: np.ndarray
    elbow: np.ndarray
    wrist: np.ndarray
    forearm_reference: np.ndarray
    twist_profile: tuple[np.ndarray, np.ndarray] | None = None  # fractions along the forearm (K,) and the
    #   sleeve's cumulative twist there (T, K), degrees (motion CSV columns S_TWIST_deg@F); None: not given

    @property
    def forearm_axis(self) -> np.ndarray:
        return normalize(self.wrist - self.elbow)

    def twist_increments_deg(self) -> np.ndarray:
        """(T,) twist increment per frame by the definition in :mod:`twistcap.geometry`."""
        return np.degrees(twist_increments(self.wrist - self.elbow, self.forearm_reference))


@dataclass(frozen=True, eq=False)
class SceneMotion:
    """Motion of the whole synthetic subject."""

    fps: float
    arms: tuple[ArmTrajectory, ...]
    torso_origin: np.ndarray  # (T, 3) mid-point of the shoulders
    torso_rotation: np.ndarray  # (T, 3, 3) columns: subject's left, up, forward (towards the camera)

    @property
    def n_frames(self) -> int:
        return len(self.torso_origin)

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.n_frames) / self.fps

    def arm(self, side: str) -> ArmTrajectory | None:
        return next((a for a in self.arms if a.side == side), None)


# Subject axes (columns: left, up, forward; right-handed) in the camera frame when facing the camera:
# the subject's left is the camera's +x, up is -y, forward (towards the camera) is -z.
_FACING = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]).T


def _rot(axis: np.ndarray, deg: np.ndarray) -> np.ndarray:
    return axis_angle_matrix(np.broadcast_to(axis, np.shape(deg) + (3,)), np.radians(deg))


def parametric_motion(config, n_frames: int, fps: float) -> SceneMotion:
    """Sinusoidal shoulder swing, elbow flexion and forearm twist for both arms.

    ``config`` is a :class:`twistcap.synth.config.ParametricMotion`. Angles follow the usual clinical sense:
    shoulder flexion lifts the arm forward, abduction sideways, internal rotation turns the flexed
    forearm towards the body, elbow flexion bends the forearm up and forward.
    """
    t = np.arange(n_frames) / fps
    c = config
    origin = np.tile([0.0, c.shoulder_height_m, c.distance_m], (n_frames, 1))
    origin[:, 0] += c.sway_m * np.sin(2 * np.pi * c.sway_hz * t)
    torso = np.tile(_FACING, (n_frames, 1, 1))
    left, up, forward = _FACING[:, 0], _FACING[:, 1], _FACING[:, 2]
    right = -left
    arms = []
    for k, side in enumerate(SIDES):
        sign = 1.0 if side == "R" else -1.0
        phase = np.radians(c.left_phase_deg) if side == "L" else 0.0
        flex = c.shoulder_flexion_deg + c.shoulder_swing_deg * np.sin(2 * np.pi * c.shoulder_hz * t + phase)
        abd = c.abduction_deg + 0.5 * c.shoulder_swing_deg * np.sin(2 * np.pi * c.shoulder_hz * t + phase + 1.1)
        elbow_flex = c.elbow_flexion_deg + c.elbow_amplitude_deg * np.sin(2 * np.pi * c.elbow_hz * t + phase + 0.7)
        twist = c.twist_amplitude_deg * np.sin(2 * np.pi * c.twist_hz * t + phase + np.radians(c.twist_phase_deg))
        shoulder = origin + sign * c.shoulder_half_width_m * right
        # Right-hand rotations in the subject frame: flexion about the subject's right axis moves the
        # hanging arm forward; abduction about the forward axis moves it outwards (sign per side);
        # internal rotation about the upper arm turns the flexed forearm towards the body.
        R_shoulder = _rot(forward, -sign * abd) @ _rot(right, flex)
        upper_dir = R_shoulder @ (-up)
        flexion_axis = np.einsum("tij,j->ti", R_shoulder, right)
        flexion_axis = np.einsum("tij,tj->ti", _rot(upper_dir, -sign * np.full(n_frames, c.internal_rotation_deg)),
                                 flexion_axis)
        fore_dir = np.einsum("tij,tj->ti", _rot(flexion_axis, elbow_flex), upper_dir)
        elbow = shoulder + c.upper_arm_length_m * upper_dir
        wrist = elbow + c.forearm_length_m * fore_dir
        # Reference at frame 0: horizontal and perpendicular to the forearm (palm facing down), then
        # carried without twist and turned by the twist angle.
        ref0 = np.cross(fore_dir[0], up)
        carried = transport(fore_dir, ref0)
        turned = np.einsum("tij,tj->ti", _rot(fore_dir, twist - twist[0]), carried)
        arms.append(ArmTrajectory(side, shoulder, elbow, wrist, turned))
    return SceneMotion(fps, tuple(arms), origin, torso)


def _elbow_ik(shoulder: np.ndarray, wrist: np.ndarray, upper: float, fore: float, pole: np.ndarray) -> np.ndarray:
    """Elbow (T, 3) for given shoulder and wrist: the two-bone solution bending towards ``pole``."""
    d = wrist - shoulder
    dist = np.clip(np.linalg.norm(d, axis=1), 1e-6, 0.999 * (upper + fore))
    w = d / np.linalg.norm(d, axis=1, keepdims=True)
    cos_a = np.clip((upper**2 + dist**2 - fore**2) / (2 * upper * dist), -1, 1)
    n = pole - np.sum(pole * w, axis=1, keepdims=True) * w
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    return shoulder + upper * (cos_a[:, None] * w + np.sqrt(1 - cos_a**2)[:, None] * n)


def crossing_motion(config, n_frames: int, fps: float) -> SceneMotion:
    """Both forearms sweep across the body in antiphase, so the wrists (and their markers) pass close to
    each other: the right arm lower and nearer the camera. Built to test identities of markers that
    share a colour. ``config`` is a :class:`twistcap.synth.config.ParametricMotion` (distances, twist);
    the sweep uses its ``shoulder_hz`` as the crossing frequency."""
    c = config
    t = np.arange(n_frames) / fps
    origin = np.tile([0.0, c.shoulder_height_m, c.distance_m], (n_frames, 1))
    torso = np.tile(_FACING, (n_frames, 1, 1))
    left, up, forward = _FACING[:, 0], _FACING[:, 1], _FACING[:, 2]
    arms = []
    sweep = np.sin(2 * np.pi * c.shoulder_hz * t)
    for side, sign in (("R", 1.0), ("L", -1.0)):
        shoulder = origin - sign * c.shoulder_half_width_m * left
        lateral = -sign * 0.33 + sign * 0.43 * (0.5 + 0.5 * sweep)  # from outside to across the midline
        height = 0.17 if side == "R" else 0.12  # metres below the shoulders
        reach = 0.30 if side == "R" else 0.24  # metres in front of the shoulders
        wrist = origin + lateral[:, None] * left - height * up + reach * forward
        pole = np.tile(-up - sign * 0.6 * left, (n_frames, 1))
        elbow = _elbow_ik(shoulder, wrist, c.upper_arm_length_m, c.forearm_length_m, pole)
        fore_dir = normalize(wrist - elbow)
        twist = c.twist_amplitude_deg * np.sin(2 * np.pi * c.twist_hz * t + (0.0 if side == "R" else 1.3))
        carried = transport(fore_dir, np.cross(fore_dir[0], up))
        ref = np.einsum("tij,tj->ti", _rot(fore_dir, twist - twist[0]), carried)
        arms.append(ArmTrajectory(side, shoulder, elbow, wrist, ref))
    return SceneMotion(fps, tuple(arms), origin, torso)


def motion_from_csv(path: str | Path, fps: float) -> SceneMotion:
    """Motion from a CSV with columns ``time_s`` and, per side S in {R, L}, ``S_SHOULDER_x/y/z``,
    ``S_ELBOW_x/y/z``, ``S_WRIST_x/y/z`` (metres, camera frame) and ``S_TWIST_deg`` (cumulative twist of the
    hand, at the wrist).

    Optional ``S_TWIST_deg@F`` columns (F a fraction from 0 at the elbow to 1 at the wrist, e.g.
    ``R_TWIST_deg@0.5``) give the sleeve's twist along the forearm (``twist_profile = "csv"``); the wrist's is
    ``S_TWIST_deg``, and the elbow's is 0 unless ``S_TWIST_deg@0`` is given. Rows are resampled to ``fps``.
    At least one side must be complete.
    """
    path = Path(path)
    try:
        with open(path, newline="") as handle:
            rows = list(csv.DictReader(handle))
    except FileNotFoundError:
        raise InputError(f"{path}: motion CSV not found") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: motion CSV is not UTF-8 text") from None
    except (csv.Error, OSError) as exc:
        raise InputError(f"{path}: cannot read the motion CSV ({type(exc).__name__})") from None
    if not rows:
        raise InputError(f"{path}: motion CSV has no rows")
    columns = set(rows[0])
    if "time_s" not in columns:
        raise InputError(f"{path}: missing column 'time_s'")

    def column(name: str) -> np.ndarray:
        try:
            return np.array([float(r[name]) for r in rows])
        except (TypeError, ValueError):
            raise InputError(f"{path}: column {name!r} has a non-numeric value") from None

    time = column("time_s")
    if np.any(np.diff(time) <= 0):
        raise InputError(f"{path}: time_s must increase strictly")
    joints = {}
    for side in SIDES:
        names = [f"{side}_{j}_{a}" for j in ("SHOULDER", "ELBOW", "WRIST") for a in "xyz"] + [f"{side}_TWIST_deg"]
        present = [n in columns for n in names]
        if not any(present):
            continue
        if not all(present):
            missing = names[present.index(False)]
            raise InputError(f"{path}: side {side} is incomplete (missing column {missing!r})")
        values = {n: column(n) for n in names}
        joints[side] = (np.stack([values[f"{side}_SHOULDER_{a}"] for a in "xyz"], -1),
                        np.stack([values[f"{side}_ELBOW_{a}"] for a in "xyz"], -1),
                        np.stack([values[f"{side}_WRIST_{a}"] for a in "xyz"], -1),
                        values[f"{side}_TWIST_deg"])
    if not joints:
        raise InputError(f"{path}: no arm columns (expected e.g. R_SHOULDER_x ... R_TWIST_deg)")
    new_t = np.arange(0.0, time[-1] - time[0] + 1e-9, 1.0 / fps) + time[0]
    arms = []
    for side, (sh, el, wr, tw) in joints.items():
        profile = _profile_columns(path, columns, side, column, tw)
        sh, el, wr = (_resample(time, x, new_t) for x in (sh, el, wr))
        tw = np.interp(new_t, time, tw)
        axis = normalize(wr - el)
        carried = transport(axis, np.cross(axis[0], [0.0, -1.0, 0.0]) + [1e-9, 0, 0])
        ref = np.einsum("tij,tj->ti", _rot(axis, tw - tw[0]), carried)
        if profile is not None:
            profile = (profile[0], np.stack([np.interp(new_t, time, a) for a in profile[1].T], axis=1))
        arms.append(ArmTrajectory(side, sh, el, wr, ref, profile))
    return _with_torso(fps, arms)


def _profile_columns(path: Path, columns: set, side: str, column, wrist_twist: np.ndarray):
    """The ``S_TWIST_deg@F`` columns of a motion CSV: (fractions (K,), twist (T, K) degrees) with the wrist's
    twist at F = 1 and none at F = 0 unless given; None when the CSV has no such column for ``side``."""
    prefix = f"{side}_TWIST_deg@"
    knots = {}
    for name in columns:
        if name.startswith(prefix):
            try:
                f = float(name[len(prefix):])
            except ValueError:
                raise InputError(f"{path}: column {name!r}: expected {prefix}F with F a number from 0 to 1") from None
            if not 0 <= f < 1:
                raise InputError(f"{path}: column {name!r}: F must be from 0 to below 1 (the wrist's twist is "
                                 f"{side}_TWIST_deg)")
            knots[f] = column(name)
    if not knots:
        return None
    knots.setdefault(0.0, np.zeros_like(wrist_twist))
    knots[1.0] = wrist_twist
    fractions = np.array(sorted(knots))
    return fractions, np.stack([knots[f] for f in fractions], axis=1)


def _with_torso(fps: float, arms: list[ArmTrajectory], up: np.ndarray | None = None) -> SceneMotion:
    """Derive the torso from the shoulders (or from the one arm present)."""
    by_side = {a.side: a for a in arms}
    n = len(arms[0].shoulder)
    up = np.array([0.0, -1.0, 0.0]) if up is None else up
    if "R" in by_side and "L" in by_side:
        origin = 0.5 * (by_side["R"].shoulder + by_side["L"].shoulder)
        right = normalize(by_side["R"].shoulder - by_side["L"].shoulder)
    else:
        arm = arms[0]
        sign = 1.0 if arm.side == "R" else -1.0
        origin = arm.shoulder + sign * 0.19 * _FACING[:, 0]
        right = np.tile(-_FACING[:, 0], (n, 1))
    up_t = normalize(up - np.sum(up * right, axis=-1, keepdims=True) * right)
    forward = np.cross(-right, up_t)
    rotation = np.stack([-right, up_t, forward], axis=-1)
    return SceneMotion(fps, tuple(arms), origin, rotation)


def _resample(time: np.ndarray, values: np.ndarray, new_time: np.ndarray) -> np.ndarray:
    from scipy.interpolate import CubicSpline

    if len(time) < 4:
        return np.stack([np.interp(new_time, time, values[:, k]) for k in range(values.shape[1])], -1)
    return CubicSpline(time, values, axis=0)(new_time)


# --- optical motion capture --------------------------------------------------------------------------

_C3D_NAMES = {
    "shoulder": ("{s}SHO", "{s}_SAJ", "{s}_SHO", "{s}ACR"),
    "elbow": ("{s}ELB",),
    "elbow_pair": (("{s}_HLE", "{s}_HME"),),
    "radial": ("{s}WRA", "{s}_RSP", "{s}RSP"),
    "ulnar": ("{s}WRB", "{s}_UHE", "{s}USP"),
}


def _c3d_axes(up: str) -> np.ndarray:
    sign = -1.0 if up.startswith("-") else 1.0
    axis = "xyz".index(up.lstrip("+-"))
    v = np.zeros(3)
    v[axis] = sign
    return v


def motion_from_c3d(path: str | Path, fps: float, *, start_s: float = 0.0, duration_s: float | None = None,
                    up: str = "+z", distance_m: float | None = None, in_place: bool = True, azimuth_deg: float = 0.0,
                    image_half_fov: tuple[float, float] = (0.55, 0.42)) -> SceneMotion:
    """Arms driven by real optical motion capture.

    Shoulder, elbow and wrist markers (Plug-in-Gait ``RSHO/RELB/RWRA/RWRB``, ISB-style
    ``R_SAJ/R_HLE/R_HME/R_RSP/R_UHE``, optionally prefixed ``Subject:``) give the joint centres; the
    radial-minus-ulnar wrist vector gives the forearm's material reference. Segment lengths are fixed
    to their medians so that the limbs stay rigid. The subject is turned to face the camera (on average
    over the span, then by ``azimuth_deg`` about the vertical), placed
    so the arms stay in view, and (``in_place``) the slow drift of the trunk is removed so that a
    walking subject walks on the spot. Data are resampled to ``fps`` with cubic splines.
    """
    from ..export.formats import read_c3d_points

    path = Path(path)
    points, names, rate = read_c3d_points(path)
    labels = [n.split(":")[-1].strip() for n in names]
    data = np.transpose(points, (2, 1, 0))  # (3, N, T)

    def find(options: tuple, side: str) -> np.ndarray | None:
        for name in options:
            if isinstance(name, tuple):
                found = [find((n,), side) for n in name]
                if all(f is not None for f in found):
                    return 0.5 * (found[0] + found[1])
                continue
            label = name.format(s=side)
            if label in labels:
                return data[:, labels.index(label), :].T.copy()
        return None

    sides = {}
    for side in SIDES:
        parts = {k: find(v, side) for k, v in _C3D_NAMES.items()}
        elbow = parts["elbow"] if parts["elbow"] is not None else parts["elbow_pair"]
        if any(x is None for x in (parts["shoulder"], elbow, parts["radial"], parts["ulnar"])):
            continue
        sides[side] = [parts["shoulder"], elbow, parts["radial"], parts["ulnar"]]
    if not sides:
        raise InputError(f"{path}: no arm with shoulder, elbow and radial/ulnar wrist markers "
                         f"(looked for {', '.join(n for n in _C3D_NAMES['shoulder'])}, ...)")
    n_total = data.shape[2]
    first = int(round(start_s * rate))
    last = n_total if duration_s is None else min(n_total, first + int(round(duration_s * rate)) + 1)
    if not 0 <= first < last - 3:
        raise InputError(f"{path}: start/duration select no frames (file has {n_total / rate:.2f} s)")
    for side in sides:
        sides[side] = [_fill_gaps(x[first:last], path) for x in sides[side]]
    time = np.arange(last - first) / rate
    new_t = np.arange(0.0, time[-1] + 1e-9, 1.0 / fps)

    up_vec = _c3d_axes(up)
    if {"R", "L"} <= set(sides):
        right = np.mean(sides["R"][0] - sides["L"][0], axis=0)
    else:
        raise InputError(f"{path}: both shoulders are needed to face the subject to the camera")
    right -= np.dot(right, up_vec) * up_vec
    right /= np.linalg.norm(right)
    right = axis_angle_matrix(up_vec, np.radians(azimuth_deg)) @ right  # seen from another side
    forward = np.cross(-right, up_vec)
    world_from_subject = np.stack([-right, up_vec, forward], axis=-1)  # left, up, forward
    cam_from_world = _FACING @ world_from_subject.T  # a rotation: both frames are right-handed

    mid = 0.5 * (sides["R"][0] + sides["L"][0])
    drift = _smooth(mid, rate, 0.5) if in_place else np.zeros_like(mid)
    drift_h = drift - np.outer(drift @ up_vec, up_vec)  # horizontal drift only
    centre = np.mean(mid - drift_h, axis=0)

    arms_cam = {}
    for side, (sh, el, ra, ul) in sides.items():
        pts = [(x - drift_h - centre) @ cam_from_world.T for x in (sh, el, ra, ul)]
        arms_cam[side] = pts
    all_pts = np.concatenate([np.concatenate(v) for v in arms_cam.values()])
    offset = -0.5 * (all_pts.min(axis=0) + all_pts.max(axis=0))
    offset[2] = 0.0
    if distance_m is None:
        distance_m = _fit_distance(all_pts + offset, image_half_fov)
    offset[2] = distance_m

    arms = []
    for side, (sh, el, ra, ul) in arms_cam.items():
        sh, el, ra, ul = (x + offset for x in (sh, el, ra, ul))
        wr = 0.5 * (ra + ul)
        # Rigid segments: keep directions, fix lengths to their medians.
        up_len = np.median(np.linalg.norm(el - sh, axis=1))
        fo_len = np.median(np.linalg.norm(wr - el, axis=1))
        el = sh + up_len * normalize(el - sh)
        wr = el + fo_len * normalize(wr - el)
        ref = ra - ul
        sh, el, wr, ref = (_resample(time, x, new_t) for x in (sh, el, wr, ref))
        el = sh + up_len * normalize(el - sh)
        wr = el + fo_len * normalize(wr - el)
        axis = normalize(wr - el)
        ref = normalize(ref - np.sum(ref * axis, axis=1, keepdims=True) * axis)
        arms.append(ArmTrajectory(side, sh, el, wr, ref))
    return _with_torso(fps, arms, up=np.array([0.0, -1.0, 0.0]))


def _fill_gaps(x: np.ndarray, path: Path) -> np.ndarray:
    """Every gap of one marker's (T, 3) samples filled linearly (the project's gap filler), the ends held at
    the first and last valid sample; a marker missing throughout is an error."""
    from ..kinematics import fill_gaps

    bad = np.isnan(x).any(axis=1)
    if bad.all():
        raise InputError(f"{path}: an arm marker has no valid sample in the selected span")
    x = fill_gaps(x[:, None], max_gap=len(x), method="linear")[:, 0]
    good = np.flatnonzero(~bad)
    x[: good[0]], x[good[-1] + 1:] = x[good[0]], x[good[-1]]
    return x


def _smooth(x: np.ndarray, rate: float, cutoff_hz: float) -> np.ndarray:
    from scipy.signal import butter, filtfilt

    if len(x) < 16:
        return np.repeat(x.mean(axis=0, keepdims=True), len(x), axis=0)
    b, a = butter(2, cutoff_hz / (0.5 * rate))
    return filtfilt(b, a, x, axis=0)


def _fit_distance(points: np.ndarray, half_fov: tuple[float, float]) -> float:
    """Smallest distance (>= 1.2 m) at which every point lies inside the given normalised half field."""
    for d in np.arange(1.2, 6.0, 0.02):
        z = points[:, 2] + d
        if np.all(z > 0.5) and np.all(np.abs(points[:, 0] / z) < half_fov[0]) and \
                np.all(np.abs(points[:, 1] / z) < half_fov[1]):
            return float(d)
    return 6.0
