"""Frozen dataclasses shared by the stages.

Conventions (see docs/conventions.md): OpenCV camera frame (x right, y down, z forward), metres, seconds;
images (H, W, 3) uint8 RGB; point maps (H, W, 3) float32 with NaN where depth is invalid; trajectories
(T, N, 3) with NaN for missing samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError, check_shape


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with optional OpenCV distortion.

    Pixel (u, v) = (column, row); integer coordinates are pixel centres, so a point on the optical
    axis projects to (cx, cy). ``depth_scale`` converts stored depth values to metres
    (metres = value / depth_scale).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()
    depth_scale: float = 1000.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value <= 0:
                raise InputError(f"camera {name} must be a positive integer, got {value!r}")
        for name in ("fx", "fy", "depth_scale"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise InputError(f"camera {name} must be a positive number, got {value!r}")
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise InputError(f"camera {name} must be finite")
        if len(self.distortion) not in (0, 4, 5, 8):
            raise InputError(f"camera distortion must have 4, 5 or 8 coefficients (OpenCV order), "
                             f"got {len(self.distortion)}")

    @property
    def matrix(self) -> np.ndarray:
        """3x3 intrinsic matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(abs(c) > 0 for c in self.distortion)


@dataclass(frozen=True, eq=False)
class Frame:
    """One synchronised colour + 3D frame.

    Attributes
    ----------
    index : int
        Frame number in the recording (file number; may skip when files are missing).
    time_s : float
        Seconds since the first frame of the recording.
    color : (H, W, 3) uint8
        RGB image.
    points : (H, W, 3) float32
        Metres in the camera frame; NaN where depth is invalid.
    right : (H, W, 3) uint8, optional
        Stereo recordings: the rectified right image (``color`` is the rectified left one), so that markers
        can be triangulated from their blobs in both views.
    """

    index: int
    time_s: float
    color: np.ndarray
    points: np.ndarray
    right: np.ndarray | None = None

    def __post_init__(self) -> None:
        check_shape("color", self.color, (None, None, 3), dtype=np.uint8)
        check_shape("points", self.points, (self.color.shape[0], self.color.shape[1], 3), dtype=np.float32)
        if self.right is not None:
            check_shape("right", self.right, self.color.shape, dtype=np.uint8)

    @property
    def depth(self) -> np.ndarray:
        """(H, W) float32 depth in metres, NaN invalid (a view of ``points``)."""
        return self.points[..., 2]


@dataclass(frozen=True)
class MarkerObservation:
    """One marker in one frame. Coordinates are NaN when the marker is lost.

    ``position`` is filtered over the frames so far (its distance along the viewing ray, causally: see
    :mod:`twistcap.markers.smoothing`); ``measured`` is this frame's measurement alone.
    """

    name: str
    position: np.ndarray  # (3,) metres, camera frame
    pixel: np.ndarray  # (2,) blob centroid (u, v)
    n_px: int
    state: str  # "tracked", "hidden" (seen, its centre too rough to report: docs/formats.md) or "lost"
    measured: np.ndarray | None = None  # (3,) this frame's own measurement (None: same as position)
    window: tuple[int, int, int, int] | None = None  # (u0, u1, v0, v1) searched in this frame, end-exclusive

    @property
    def tracked(self) -> bool:
        return self.state == "tracked"


@dataclass(frozen=True)
class Flow3D:
    """3D flow of surface points between two frames.

    Attributes
    ----------
    start, end : (M, 3) float
        Metres, camera frame. Rows where ``valid`` is False may hold NaN.
    score : (M,) float
        Histogram distance of the accepted match (lower is better).
    valid : (M,) bool
        True where the match passed every check.
    start_px, end_px : (M, 2) float
        Image positions (u, v) of start (frame a) and end (frame b).
    start_sigma_m, end_sigma_m : (M,) float
        Standard deviation of each start's and end's depth where the flow stage measured it (stereo Lucas-
        Kanade), NaN where it did not.
    """

    start: np.ndarray
    end: np.ndarray
    score: np.ndarray
    valid: np.ndarray
    start_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    end_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    start_sigma_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    end_sigma_m: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return int(self.start.shape[0])

    @property
    def vectors(self) -> np.ndarray:
        """(M, 3) displacement end - start."""
        return self.end - self.start

    def accepted(self) -> "Flow3D":
        """Only the valid rows."""
        v = self.valid
        def rows(a: np.ndarray) -> np.ndarray:
            return a[v] if len(a) else a

        return Flow3D(self.start[v], self.end[v], self.score[v], self.valid[v], rows(self.start_px),
                      rows(self.end_px), rows(self.start_sigma_m), rows(self.end_sigma_m))
