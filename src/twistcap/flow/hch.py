"""HCH: height-colour histograms of surface neighbourhoods (after Aoki & Koshimizu, IEICE J89-D(9), 2006).

For a surface point p of a point map, N(p) is the set of valid points within ``radius_m`` of p (found in the
pixel window that radius covers at p's depth). A plane is fitted to N(p) by PCA; its normal, oriented towards
the camera, defines each neighbour's **height** (signed distance from the plane). Each neighbour also has a
**colour**: lightness relative to the mean lightness of N(p) (so a change of lighting gain leaves it alone)
and two chromatic channels (CIELab a*, b*; or hue and saturation). The descriptor concatenates, for each of
``rings`` radial rings of equal area, the normalised soft-binned histograms of height, relative lightness and
the two chromatic channels. Nothing in it depends on a direction within the tangent plane, so it does not
change when the surface turns about its normal.

This module is the NumPy reference. ``twistcap.flow._hch_kernels`` holds numba twins used on the hot path; the
tests check that the two agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..calib.camera import ray_map
from ..config import HCHConfig
from ..types import CameraModel, Frame


class DescriptorCache:
    """Descriptors of one frame, computed on first use: a pixel visited by several searches (neighbouring
    invisible markers, the forward-backward check, the next frame pair) is described once."""

    def __init__(self, shape: tuple[int, int], config: HCHConfig, capacity: int = 16384) -> None:
        # Room for a busy frame's descriptors from the start (two links reserve up to ~6000 ahead of a search):
        # growing copies the store, while np.empty's untouched pages cost nothing.
        from ._hch_kernels import pack_params

        self.config = config
        self.params = pack_params(config)
        self.slots = np.zeros(shape, dtype=np.int32)  # slot + 1 of each described pixel, 0 for none yet
        # Rows are written whole by the kernel before use: no need to clear them.
        self.store = np.empty((capacity, descriptor_length(config)))
        self.planes = np.empty((capacity, 6))
        self.ok = np.zeros(capacity, dtype=np.bool_)
        self.count = np.zeros(1, dtype=np.int64)

    @property
    def full(self) -> bool:
        return int(self.count[0]) >= len(self.store)

    def reserve(self, extra: int) -> None:
        """Make room for ``extra`` more descriptors (kernels return -1 rather than overflow)."""
        need = int(self.count[0]) + extra
        if need <= len(self.store):
            return
        size = max(need, 2 * len(self.store))
        for name in ("store", "planes", "ok"):
            old = getattr(self, name)
            new = np.empty((size,) + old.shape[1:], dtype=old.dtype)
            new[: len(old)] = old
            setattr(self, name, new)


@dataclass(frozen=True, eq=False)
class FlowFrame:
    """A frame prepared for HCH: contiguous points, colour feature planes and the camera rays.

    Attributes
    ----------
    points : (H, W, 3) float32, NaN invalid
    colors : (H, W, 3) uint8 feature planes: lightness, chroma 1, chroma 2
    rays : (H, W, 2) float32 normalised pixel coordinates
    fx : float
    cache : DescriptorCache
        Memo of this frame's descriptors (transparent: results do not depend on it).
    """

    points: np.ndarray
    colors: np.ndarray
    rays: np.ndarray
    fx: float
    index: int = 0
    cache: DescriptorCache | None = None
    lightness: np.ndarray | None = None  # (H, W) uint8 contiguous copy of colors[..., 0] (for Lucas-Kanade)
    lightness_f32: np.ndarray | None = None  # the same as float32, and its gradients (inside the ROI only)
    gradient_x: np.ndarray | None = None
    gradient_y: np.ndarray | None = None
    right_lightness: np.ndarray | None = None  # stereo: rectified right lightness (float32) ...
    stereo_q: np.ndarray | None = None  # ... and the pair's disparity-to-depth matrix
    time_s: float = 0.0  # the frame's time (seconds since the recording's first frame)


def prepare_frame(frame: Frame, camera: CameraModel, config: HCHConfig,
                  roi: tuple[int, int, int, int] | None = None, stereo_q: np.ndarray | None = None) -> FlowFrame:
    """Colour feature planes for the HCH (``lab``: L, a*, b*; ``hsv``: V, H, S; uint8 as OpenCV gives them).

    ``roi`` (u0, u1, v0, v1) limits the colour conversion to the part of the image the flow will look at;
    outside it the planes are zero. With ``stereo_q`` and a frame carrying its rectified right image, start
    and end points of flows get their depth from a sub-pixel stereo refinement (see ``flow.lk``).
    """
    u0, u1, v0, v1 = roi if roi is not None else (0, frame.color.shape[1], 0, frame.color.shape[0])
    color = np.ascontiguousarray(frame.color[v0:v1, u0:u1])
    planes = np.zeros(frame.color.shape, dtype=np.uint8)
    if color.size:
        if config.color_space == "lab":
            planes[v0:v1, u0:u1] = cv2.cvtColor(color, cv2.COLOR_RGB2Lab)
        else:
            planes[v0:v1, u0:u1] = cv2.cvtColor(color, cv2.COLOR_RGB2HSV)[..., [2, 0, 1]]
    from .lk import gradients

    points = np.ascontiguousarray(frame.points, dtype=np.float32)
    # Zeros outside the ROI. np.zeros, not zeros_like or a copy of the whole plane: calloc'd pages cost
    # nothing until the ROI is written into them.
    light = np.zeros(planes.shape[:2], dtype=np.uint8)
    light_f = np.zeros(light.shape, dtype=np.float32)
    gx = np.zeros(light.shape, dtype=np.float32)
    gy = np.zeros(light.shape, dtype=np.float32)
    if color.size:
        light[v0:v1, u0:u1] = planes[v0:v1, u0:u1, 0]
        light_f[v0:v1, u0:u1] = light[v0:v1, u0:u1]
        gx[v0:v1, u0:u1], gy[v0:v1, u0:u1] = gradients(light_f[v0:v1, u0:u1])
    right = None
    if stereo_q is not None and frame.right is not None:
        right = np.zeros(light.shape, dtype=np.float32)
        if color.size:
            ru0 = 0  # the right view of the ROI lies up to the largest disparity to the left
            right[v0:v1, ru0:u1] = cv2.cvtColor(np.ascontiguousarray(frame.right[v0:v1, ru0:u1]),
                                                cv2.COLOR_RGB2Lab)[..., 0]
    return FlowFrame(points, planes, ray_map(camera), float(camera.fx), frame.index,
                     DescriptorCache(points.shape[:2], config), light, light_f, gx, gy, right,
                     None if right is None else np.asarray(stereo_q, dtype=np.float64), float(frame.time_s))


def descriptor_length(config: HCHConfig) -> int:
    return config.rings * (config.height_bins + config.lightness_bins + 2 * config.chroma_bins)


def total_weight(config: HCHConfig) -> float:
    """Sum of the histogram weights: each ring has one height (weighted) and three colour histograms."""
    return config.rings * (config.height_weight + 3.0)


def _soft_bins(x: np.ndarray, lo: float, hi: float, bins: int, circular: bool = False):
    """Linear-interpolation binning: (i0, i1, w0, w1) arrays."""
    pos = (x - lo) / (hi - lo) * bins - 0.5
    if circular:
        i0 = np.floor(pos)
        w1 = pos - i0
        i0 = i0.astype(np.int64) % bins
        return i0, (i0 + 1) % bins, 1.0 - w1, w1
    pos = np.clip(pos, 0.0, bins - 1.0)
    i0 = np.minimum(np.floor(pos).astype(np.int64), bins - 1)
    w1 = pos - i0
    return i0, np.minimum(i0 + 1, bins - 1), 1.0 - w1, w1


def _window_offsets(max_half: int) -> np.ndarray:
    r = np.arange(-max_half, max_half + 1)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    return np.stack([dy.ravel(), dx.ravel()], axis=-1)


def smallest_eigenvector(cov: np.ndarray) -> np.ndarray:
    """(M, 3) unit eigenvectors of the smallest eigenvalue of symmetric (M, 3, 3) matrices."""
    _, vecs = np.linalg.eigh(cov)
    return vecs[..., :, 0]


def hch_descriptors(ff: FlowFrame, pixels: np.ndarray, config: HCHConfig) -> tuple[np.ndarray, np.ndarray,
                                                                                   np.ndarray]:
    """HCH descriptors of integer ``pixels`` (M, 2) (u, v).

    Returns
    -------
    desc : (M, D) float64
        Weighted, per-ring normalised histograms (D = :func:`descriptor_length`).
    plane : (M, 6) float64
        Centroid (3) and unit normal (3, towards the camera) of N(p).
    valid : (M,) bool
        False where p has no depth or fewer than ``min_points`` neighbours.
    """
    c = config
    pixels = np.asarray(pixels, dtype=np.int64)
    M = len(pixels)
    H, W = ff.points.shape[:2]
    D = descriptor_length(c)
    desc = np.zeros((M, D))
    plane = np.full((M, 6), np.nan)
    valid = np.zeros(M, dtype=bool)
    if M == 0:
        return desc, plane, valid
    u, v = pixels[:, 0], pixels[:, 1]
    p = ff.points[v, u].astype(np.float64)
    z = p[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(z > 0, c.radius_m * ff.fx / z, 0.0)
    max_half = int(np.ceil(np.nanmax(rho))) if np.isfinite(rho).any() and M else 0
    offs = _window_offsets(max_half)
    qv = v[:, None] + offs[None, :, 0]
    qu = u[:, None] + offs[None, :, 1]
    inside = (qv >= 0) & (qv < H) & (qu >= 0) & (qu < W)
    qv, qu = np.clip(qv, 0, H - 1), np.clip(qu, 0, W - 1)
    q = ff.points[qv, qu].astype(np.float64)  # (M, K, 3)
    col = ff.colors[qv, qu].astype(np.float64)
    in_disc = (offs[None, :, 0] ** 2 + offs[None, :, 1] ** 2) <= rho[:, None] ** 2
    d3 = np.linalg.norm(q - p[:, None, :], axis=2)
    nb = inside & in_disc & (d3 <= c.radius_m)  # NaN distances compare False
    n = nb.sum(axis=1)
    ok = np.isfinite(z) & (n >= c.min_points)
    w = nb.astype(np.float64)
    qz = np.where(nb[..., None], q, 0.0)
    centroid = qz.sum(axis=1) / np.maximum(n, 1)[:, None]
    d = np.where(nb[..., None], q - centroid[:, None, :], 0.0)
    cov = np.einsum("mki,mkj->mij", d, d) / np.maximum(n, 1)[:, None, None]
    cov[~ok] = np.eye(3)
    normal = smallest_eigenvector(cov)
    flip = np.sum(normal * centroid, axis=1) > 0  # towards the camera: n . c < 0
    normal[flip] *= -1
    heights = np.einsum("mki,mi->mk", d, normal)
    mean_light = (col[..., 0] * w).sum(axis=1) / np.maximum(n, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        light = col[..., 0] / np.maximum(mean_light, 1e-6)[:, None]
    d3n = np.where(nb, d3, 0.0) / c.radius_m
    ring = np.minimum((c.rings * d3n ** 2).astype(np.int64), c.rings - 1)  # rings of equal area
    ring = np.where(nb, ring, 0)
    if c.color_space == "lab":
        ch1 = _soft_bins(col[..., 1], 128 - c.chroma_range, 128 + c.chroma_range, c.chroma_bins)
        ch2 = _soft_bins(col[..., 2], 128 - c.chroma_range, 128 + c.chroma_range, c.chroma_bins)
    else:
        ch1 = _soft_bins(col[..., 1], 0.0, 180.0, c.chroma_bins, circular=True)
        ch2 = _soft_bins(col[..., 2], 0.0, 4 * c.chroma_range, c.chroma_bins)
    parts = [(_soft_bins(heights, -c.height_range_m, c.height_range_m, c.height_bins), c.height_bins,
              c.height_weight),
             (_soft_bins(light, 1 - c.lightness_range, 1 + c.lightness_range, c.lightness_bins), c.lightness_bins,
              1.0),
             (ch1, c.chroma_bins, 1.0), (ch2, c.chroma_bins, 1.0)]
    per_ring = c.height_bins + c.lightness_bins + 2 * c.chroma_bins
    rows = np.repeat(np.arange(M)[:, None], offs.shape[0], axis=1)
    ring_count = np.zeros((M, c.rings))
    np.add.at(ring_count, (rows[nb], ring[nb]), 1.0)
    offset = 0
    for (i0, i1, w0, w1), bins, weight in parts:
        base = ring * per_ring + offset
        np.add.at(desc, (rows[nb], (base + i0)[nb]), w0[nb])
        np.add.at(desc, (rows[nb], (base + i1)[nb]), w1[nb])
        for j in range(c.rings):
            sl = slice(j * per_ring + offset, j * per_ring + offset + bins)
            desc[:, sl] *= weight / np.maximum(ring_count[:, j], 1.0)[:, None]
        offset += bins
    desc[~ok] = 0.0
    plane[ok, :3] = centroid[ok]
    plane[ok, 3:] = normal[ok]
    valid[:] = ok
    return desc, plane, valid


def histogram_distance(a: np.ndarray, b: np.ndarray, config: HCHConfig) -> np.ndarray:
    """Distance between descriptors (..., D), normalised to [0, 1] (0 = identical)."""
    W = total_weight(config)
    if config.distance == "chi2":
        s = a + b
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(s > 0, (a - b) ** 2 / s, 0.0)
        return 0.5 * t.sum(axis=-1) / W
    if config.distance == "intersection":
        return 1.0 - np.minimum(a, b).sum(axis=-1) / W
    bc = np.sqrt(a * b).sum(axis=-1) / W
    return np.sqrt(np.clip(1.0 - bc, 0.0, None))
