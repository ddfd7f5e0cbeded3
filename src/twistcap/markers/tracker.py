"""Predictive colour-marker tracking: the one stateful stage.

Per frame and marker: predict the image position (alpha-beta filter), threshold only a window around
it (sized from the marker's apparent size and speed, growing while the marker is lost), label the
connected components, pick the one nearest the prediction, take its 3D position from the blob's
points, and re-centre the HSV range on the colour seen. Markers whose HSV ranges overlap form a group
whose blobs are assigned jointly, so two markers never take the same blob and identities hold when
same-coloured markers pass close to each other.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..config import MarkerSpec, SessionConfig
from ..errors import InputError, TwistcapWarning
from ..types import CameraModel, Frame, MarkerObservation
from ._kernels import blob_position, component_pixels, mean_hsv_at
from .centroid import depth_on_ray, hidden_disc_centre
from .smoothing import DepthFilter
from .hsv import adapt_center, adapted_bounds, range_center, threshold

_NAN3 = np.full(3, np.nan)
_NAN2 = np.full(2, np.nan)
# Of a marker's disc: a partly hidden blob showing less, whose outline cannot place the centre either, is "hidden":
# the points of a part of a cap fix its centre only to a few millimetres (enough to follow it, not to report it).
_MIN_SHOWING = 0.5
_SLIVER = 0.05  # of a marker's disc: less showing, with no centre from its outline, and it counts as lost


def located(observation: MarkerObservation) -> bool:
    """Whether ``observation`` says where its marker is, at least roughly: tracked, or hidden (seen, its centre too
    rough to report, near enough for a twist link's end or a drawing)."""
    return observation.state != "lost"


@dataclass
class _State:
    spec: MarkerSpec
    center: np.ndarray
    half: np.ndarray
    center0: np.ndarray
    uv: np.ndarray | None = None
    vel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    vel_known: bool = False  # False until two detections in a row have given a velocity
    pos: np.ndarray | None = None
    vel3: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius_px: float = 8.0
    lost: int = 0
    seen: bool = False
    bounds: tuple = ()
    depth: DepthFilter = field(default_factory=DepthFilter)
    time_s: float | None = None  # of the last detection
    steps: int = 1  # frame periods since the last frame processed (more than 1 when frames were dropped)
    window: tuple = ()  # (u0, u1, v0, v1) searched in the current frame, set once per frame

    def refresh_bounds(self) -> None:
        self.bounds = adapted_bounds(self.center, self.half, self.center0)

    def predicted(self) -> np.ndarray | None:
        if self.uv is None:
            return None
        return self.uv + self.vel * self.steps if self.lost == 0 else self.uv


@dataclass
class _Blob:
    u: float
    v: float
    area: int
    rows: np.ndarray  # global pixel rows (int64)
    cols: np.ndarray  # global pixel columns
    hsv: np.ndarray  # HSV of the window the blob was found in
    u0: int  # window origin
    v0: int

    def subset(self, keep: np.ndarray) -> "_Blob":
        rows, cols = self.rows[keep], self.cols[keep]
        return _Blob(float(cols.mean()), float(rows.mean()), len(rows), rows, cols, self.hsv, self.u0, self.v0)


def _ranges_overlap(a: MarkerSpec, b: MarkerSpec) -> bool:
    def hues(spec):
        lo, hi = spec.hsv_low[0], spec.hsv_high[0]
        return set(range(lo, hi + 1)) if lo <= hi else set(range(lo, 180)) | set(range(0, hi + 1))

    if not hues(a) & hues(b):
        return False
    return all(max(a.hsv_low[i], b.hsv_low[i]) <= min(a.hsv_high[i], b.hsv_high[i]) for i in (1, 2))


def colour_groups(markers: tuple[MarkerSpec, ...]) -> list[list[int]]:
    """Indices of markers grouped by overlapping HSV ranges (connected components of the overlap graph)."""
    n = len(markers)
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if _ranges_overlap(markers[i], markers[j]):
                parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(root(i), []).append(i)
    return list(groups.values())


class MarkerTracker:
    """Track the markers of ``config`` through frames of ``camera``.

    >>> # tracker = MarkerTracker(config, recording.camera)
    >>> # for frame in recording: observations = tracker.update(frame)
    """

    def __init__(self, config: SessionConfig, camera: CameraModel, *, stereo_q: np.ndarray | None = None,
                 fps: float = 30.0) -> None:
        """``stereo_q``: the disparity-to-depth matrix of a rectified stereo pair; markers are then
        triangulated from their blob centroids in both images (frames must carry ``right``). ``fps``: the
        nominal frame rate (the filters' time step; frames may arrive with gaps)."""
        self.config = config
        self.fps = float(fps)
        self._last_time: float | None = None
        self.tc = config.tracker
        self.camera = camera
        self.stereo_q = None if stereo_q is None else np.asarray(stereo_q, dtype=np.float64)
        self.states: list[_State] = []
        for spec in config.marker:
            c, h = range_center(spec.hsv_low, spec.hsv_high)
            state = _State(spec, c.copy(), h, c.copy())
            state.refresh_bounds()
            self.states.append(state)
        self.groups = colour_groups(config.marker)
        self.frames_seen = 0
        self._max_shift = np.asarray(self.tc.adapt_max_shift, dtype=np.float64)

    # --- windows --------------------------------------------------------------------------------------
    def _window(self, s: _State) -> tuple[int, int, int, int]:
        """(u0, u1, v0, v1) end-exclusive; the whole image before the first detection."""
        W, H = self.camera.width, self.camera.height
        p = s.predicted()
        if p is None or self.tc.full_frame or 0 < self.tc.full_search_after <= s.lost:
            return 0, W, 0, H  # lost for a while (hidden, or out of view and back elsewhere): look everywhere
        tc = self.tc
        speed = (abs(s.vel[0]) + abs(s.vel[1])) * s.steps
        half = tc.window_radius_factor * s.radius_px + tc.speed_factor * speed + tc.window_margin_px
        half += s.lost * (tc.lost_growth_px + speed)
        if not s.vel_known:  # just (re)acquired, motion unknown: frames dropped since count like lost ones
            half += (s.steps - 1) * tc.lost_growth_px
        u, v = p
        return (max(0, int(u - half)), min(W, int(u + half) + 1), max(0, int(v - half)), min(H, int(v + half) + 1))

    # --- detection ------------------------------------------------------------------------------------
    def _blobs(self, image: np.ndarray, rect: tuple[int, int, int, int], members: list[_State]) -> list[_Blob]:
        """Blobs of the members' colours in ``rect`` (u0, u1, v0, v1) of an (H, W, 3) RGB image."""
        u0, u1, v0, v1 = rect
        if u1 - u0 < 2 or v1 - v0 < 2:
            return []
        hsv = cv2.cvtColor(image[v0:v1, u0:u1], cv2.COLOR_RGB2HSV)
        mask = None
        for s in members:
            low, high, wraps = s.bounds
            m = threshold(hsv, low, high, wraps)
            mask = m if mask is None else cv2.bitwise_or(mask, m)
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        blobs = []
        min_px = self.tc.min_px
        for k in range(1, n):
            area = int(stats[k, 4])
            if area < min_px:
                continue
            x, y, w, h = (int(a) for a in stats[k, :4])
            rows, cols = component_pixels(labels, k, x, y, w, h, u0, v0)
            blobs.append(_Blob(float(centroids[k, 0]) + u0, float(centroids[k, 1]) + v0, area, rows, cols, hsv,
                               u0, v0))
        return blobs

    def _group_blobs(self, frame: Frame, members: list[_State]) -> list[_Blob]:
        """Blobs in the union of the members' windows (overlapping windows merged, so no blob twice)."""
        if len(members) == 1:
            return self._blobs(frame.color, members[0].window, members)
        rects = [list(s.window) for s in members]
        merged = True
        while merged and len(rects) > 1:
            merged = False
            for i in range(len(rects)):
                for j in range(i + 1, len(rects)):
                    a, b = rects[i], rects[j]
                    if a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]:
                        rects[i] = [min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])]
                        del rects[j]
                        merged = True
                        break
                if merged:
                    break
        blobs = []
        for rect in rects:
            blobs += self._blobs(frame.color, tuple(rect), members)
        return blobs

    # --- assignment -----------------------------------------------------------------------------------
    def _choose_single(self, s: _State, blobs: list[_Blob]) -> _Blob | None:
        if not blobs:
            return None
        p = s.predicted()
        if p is None:
            if s.spec.initial_px is not None:
                hint = np.asarray(s.spec.initial_px)
                d = [np.hypot(b.u - hint[0], b.v - hint[1]) for b in blobs]
                k = int(np.argmin(d))
                return blobs[k] if d[k] <= self.tc.init_max_distance_px else None
            return max(blobs, key=lambda b: b.area)
        if len(blobs) == 1:
            return blobs[0]
        pu, pv = float(p[0]), float(p[1])
        d = [math.hypot(b.u - pu, b.v - pv) for b in blobs]
        limit = min(d) + s.radius_px  # nearest to the prediction, then the largest of those
        return max((b for b, dist in zip(blobs, d) if dist <= limit), key=lambda b: b.area)

    def _assign_group(self, members: list[_State], blobs: list[_Blob]) -> list[tuple[_State, _Blob]]:
        if len(members) == 1:
            b = self._choose_single(members[0], blobs)
            return [(members[0], b)] if b is not None else []
        if not blobs:
            return []
        if all(s.predicted() is None for s in members) and not all(s.spec.initial_px for s in members):
            return self._assign_left_to_right(members, blobs)
        from scipy.optimize import linear_sum_assignment

        big = 1e6
        cost = np.full((len(members), len(blobs)), big)
        for i, s in enumerate(members):
            p = s.predicted()
            gate = np.inf
            if p is None and s.spec.initial_px is not None:
                p, gate = np.asarray(s.spec.initial_px), self.tc.init_max_distance_px
            if p is None:
                cost[i] = big / 2  # never seen: takes a blob no tracked marker claims
                continue
            u0, u1, v0, v1 = s.window
            for j, b in enumerate(blobs):
                if u0 <= b.u < u1 and v0 <= b.v < v1:
                    d = float(np.hypot(b.u - p[0], b.v - p[1]))
                    if d <= gate:
                        cost[i, j] = d
        rows, cols = linear_sum_assignment(cost)
        pairs = [(members[i], blobs[j]) for i, j in zip(rows, cols) if cost[i, j] < big]
        return self._split_merged(members, blobs, pairs)

    def _assign_left_to_right(self, members: list[_State], blobs: list[_Blob]) -> list[tuple[_State, _Blob]]:
        """First frame, shared colour, no hints: blobs left to right take the markers in config order."""
        if len(blobs) != len(members):
            names = ", ".join(s.spec.name for s in members)
            raise InputError(f"markers {names} share a colour: expected {len(members)} blobs in the first frame, "
                             f"found {len(blobs)}; give initial_px for these markers in the config")
        return list(zip(members, sorted(blobs, key=lambda b: b.u)))

    def _split_merged(self, members, blobs, pairs):
        """Two same-coloured markers touching form one blob: share its pixels by the nearer prediction."""
        taken = {id(b): s for s, b in pairs}
        out = list(pairs)
        for s in members:
            if any(m is s for m, _ in pairs) or s.predicted() is None:
                continue
            p = s.predicted()
            for b in blobs:
                owner = taken.get(id(b))
                if owner is None or owner.predicted() is None:
                    continue
                q = owner.predicted()
                expected = np.pi * owner.radius_px ** 2
                close = np.hypot(b.u - p[0], b.v - p[1]) < 3 * s.radius_px
                if b.area > 1.6 * expected and close:
                    mine = (b.cols - p[0]) ** 2 + (b.rows - p[1]) ** 2 < (b.cols - q[0]) ** 2 + (b.rows - q[1]) ** 2
                    if mine.sum() >= self.tc.min_px and (~mine).sum() >= self.tc.min_px:
                        part, rest = b.subset(mine), b.subset(~mine)
                        out = [(m, rest if m is owner else bb) for m, bb in out]
                        out.append((s, part))
                        break
        return out

    # --- update ---------------------------------------------------------------------------------------
    def update(self, frame: Frame) -> list[MarkerObservation]:
        """Observations of every configured marker in ``frame`` (config order)."""
        # Live capture drops frames when it falls behind: predict across the real time step.
        steps = 1 if self._last_time is None else max(1, round((frame.time_s - self._last_time) * self.fps))
        self._last_time = frame.time_s
        for s in self.states:
            s.steps = steps
            s.window = self._window(s)
        found: dict[int, _Blob] = {}
        for group in self.groups:
            members = [self.states[i] for i in group]
            blobs = self._group_blobs(frame, members)
            for s, b in self._assign_group(members, blobs):
                found[id(s)] = b
        out = []
        radius = self.config.marker_radius_m or 0.0
        points = np.ascontiguousarray(frame.points)
        for s in self.states:
            b = found.get(id(s))
            position = None
            hidden = False
            if b is not None:
                if self.stereo_q is not None and frame.right is not None:
                    position = self._triangulate(frame, s, b)
                if position is None:
                    position = blob_position(points, b.rows, b.cols, radius, self.tc.depth_outlier_m, 3)
                    if radius > 0 and position[2] == position[2]:
                        b, centred = self._centred(points, b, position, radius)
                        if centred:
                            position = self._on_centroid_ray(points, b, position, radius)
                        elif b.area < _SLIVER * self._disc_area(position, radius):
                            position = None  # a sliver of a marker, its centre unknown: lost, not guessed
                        else:  # its centre from a free sphere fit: good enough to follow, not always to report
                            hidden = b.area < _MIN_SHOWING * self._disc_area(position, radius)
                if position is not None and s.pos is not None and s.lost == 0 and position[2] == position[2]:
                    if abs(position[2] - (s.pos[2] + s.vel3[2] * s.steps)) > self.tc.depth_gate_m:
                        position = None  # same colour, wrong depth: not this marker
            if b is None or position is None or position[2] != position[2]:
                self._mark_lost(s)
                out.append(MarkerObservation(s.spec.name, _NAN3, _NAN2, 0, "lost", window=s.window))
                continue
            filtered = self._filtered(s, position, frame.time_s)
            self._mark_found(s, b, position)
            out.append(MarkerObservation(s.spec.name, filtered, np.array([b.u, b.v]), b.area,
                                         "hidden" if hidden else "tracked", position, s.window))
        if self.frames_seen == 0:
            missing = [s.spec.name for s in self.states if not s.seen]
            if missing:
                warnings.warn(f"marker(s) {', '.join(missing)} not found in the first frame; they stay lost "
                              f"until seen", TwistcapWarning, stacklevel=2)
        self.frames_seen += 1
        return out

    def _whole(self, b: _Blob, position: np.ndarray, radius: float) -> bool:
        """Whether the blob shows the whole marker: clear of the image border and about as large as a sphere of
        ``radius`` at ``position`` looks (a partly hidden marker's centroid is off its centre)."""
        W, H = self.camera.width, self.camera.height
        if b.cols.min() <= 0 or b.rows.min() <= 0 or b.cols.max() >= W - 1 or b.rows.max() >= H - 1:
            return False
        return b.area >= 0.8 * self._disc_area(position, radius)

    def _disc_radius_px(self, position: np.ndarray, radius: float) -> float:
        """Radius in pixels of the disc that a sphere of ``radius`` at ``position`` covers."""
        return self.camera.fx * radius / float(position[2])

    def _disc_area(self, position: np.ndarray, radius: float) -> float:
        """Pixels of the disc that a whole sphere of ``radius`` at ``position`` covers."""
        return math.pi * self._disc_radius_px(position, radius) ** 2

    def _centred(self, points: np.ndarray, b: _Blob, position: np.ndarray, radius: float) -> tuple[_Blob, bool]:
        """(the blob, whether its (u, v) is the marker's image centre): the centroid of a whole blob, or for a
        partly hidden one the centre of the disc that its outline's visible part draws (:func:`hidden_disc_centre`,
        which replaces (u, v)). False where neither holds (a free sphere fit then)."""
        whole = self._whole(b, position, radius)
        if not whole or b.area < 0.97 * self._disc_area(position, radius):
            centre = hidden_disc_centre(b.rows, b.cols, points, self._disc_radius_px(position, radius),
                                        float(position[2]), radius)
            if centre is not None:
                return replace(b, u=centre[0], v=centre[1]), True
        return b, whole

    def _on_centroid_ray(self, points: np.ndarray, b: _Blob, position: np.ndarray, radius: float) -> np.ndarray:
        """The marker's centre on the ray through its blob's image centroid (:func:`depth_on_ray`)."""
        from ..calib.camera import normalized_coordinates

        x, y = normalized_coordinates(np.array([b.u]), np.array([b.v]), self.camera)
        ray = np.array([x[0], y[0], 1.0])
        ray /= np.linalg.norm(ray)
        t = depth_on_ray(points[b.rows, b.cols], ray, radius, float(position @ ray), outlier_m=self.tc.depth_outlier_m)
        return t * ray if np.isfinite(t) else position

    def _triangulate(self, frame: Frame, s: _State, b: _Blob) -> np.ndarray | None:
        """Marker centre from its blob's centroid in both rectified images: the image of a sphere is centred
        (to within (R/Z)^2) on the projection of its centre, so no surface bias to correct. None when the
        right-image blob is missing or looks different (partly hidden in one view)."""
        sc = self.config.stereo
        r = max(s.radius_px, float(np.sqrt(b.area / np.pi)))
        H, W = frame.right.shape[:2]
        v0, v1 = max(0, int(b.v - 2 * r - 2)), min(H, int(b.v + 2 * r + 3))
        d_lo, d_hi = sc.min_disparity, sc.min_disparity + sc.num_disparities
        u0, u1 = max(0, int(b.u - d_hi - 2 * r)), min(W, int(b.u - d_lo + 2 * r + 1))
        if u1 - u0 < 2 or v1 - v0 < 2:
            return None
        blobs = self._blobs(frame.right, (u0, u1, v0, v1), [s])
        best, best_cost = None, np.inf
        for c in blobs:
            if not 0.6 * b.area <= c.area <= 1.6 * b.area or abs(c.v - b.v) > 0.25 * r + 1.0:
                continue
            cost = abs(c.v - b.v) + abs(c.area - b.area) / b.area
            if cost < best_cost:
                best, best_cost = c, cost
        if best is None:
            return None
        X = self.stereo_q @ np.array([b.u, b.v, b.u - best.u, 1.0])
        return X[:3] / X[3] if X[3] != 0 and X[2] / X[3] > 0 else None

    def _filtered(self, s: _State, position: np.ndarray, time_s: float) -> np.ndarray:
        """The position with its distance along the ray filtered over the frames since the marker was last
        (re)acquired (:class:`DepthFilter`)."""
        if s.lost > 0 or s.time_s is None or not self.config.tracker.filter_depth:
            s.depth.reset()
        dt = 1.0 if s.time_s is None else max((time_s - s.time_s) * self.fps, 1e-3)
        s.time_s = time_s
        distance = float(np.linalg.norm(position))
        return position * (s.depth.update(distance, dt) / distance)

    def _mark_found(self, s: _State, b: _Blob, position: np.ndarray) -> None:
        tc = self.tc
        meas = np.array([b.u, b.v])
        if s.uv is None or s.lost > 0:
            s.uv, s.vel, s.vel_known = meas, np.zeros(2), False
            s.pos, s.vel3 = position, np.zeros(3)
        else:
            s.vel_known = True
            # alpha-beta filter on (u, v, x, y, z) at once: one small array op instead of many
            state = np.concatenate([s.uv, s.pos])
            vel = np.concatenate([s.vel, s.vel3])
            pred = state + vel * s.steps
            r = np.concatenate([meas, position]) - pred
            state = pred + tc.alpha * r
            vel = vel + tc.beta * r / s.steps
            s.uv, s.pos, s.vel, s.vel3 = state[:2], state[2:], vel[:2], vel[2:]
        s.radius_px = 0.6 * s.radius_px + 0.4 * float(np.sqrt(b.area / np.pi)) if s.seen else \
            float(np.sqrt(b.area / np.pi))
        s.lost = 0
        s.seen = True
        if tc.adapt_rate > 0:
            seen = mean_hsv_at(b.hsv, b.rows, b.cols, b.u0, b.v0, float(s.center[0]))
            s.center = adapt_center(s.center, seen, s.center0, tc.adapt_rate, self._max_shift)
            s.refresh_bounds()

    def _mark_lost(self, s: _State) -> None:
        if s.seen:
            if s.lost == 0 and s.uv is not None:
                s.uv = s.uv + s.vel * s.steps  # last prediction; the window grows around it
            s.lost += 1
