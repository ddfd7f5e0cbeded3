"""Where the invisible markers go: surface points of a link's region with enough texture for matching and
refinement, spread evenly, and their surface normals."""

from __future__ import annotations

import cv2
import numpy as np

from ..config import FlowConfig
from ..errors import ShapeError
from . import _hch_kernels as HK
from .hch import FlowFrame
from .match import describe_pixels, lk_half_window


def texture_score(ff: FlowFrame, bbox: tuple[int, int, int, int], *, shape_weight: float = 0.0,
                  block: int = 5) -> np.ndarray:
    """Texture / shape score inside ``bbox`` (u0, u1, v0, v1), in units of "just enough texture" (1.0).

    Colour: the smaller structure-tensor eigenvalue of the lightness (0..1), over 5e-4 (a uniform glove or
    face scores below 0.1, a printed sleeve 1-20). Shape (``shape_weight`` > 0): the same for the surface
    relief in millimetres (smoothed depth minus its local mean, zero across depth edges), over 1 mm^2.
    """
    # Computed on the box grown by the operators' reach, so that the points at its border see the image around
    # them: OpenCV mirrors a crop at its edges, and a mirrored edge is a corner (a chevron) to the tensor.
    # The relief's smoothing (Gaussian 1.5 px, 9-px box and extrema) reaches about 12 px further.
    u0, u1, v0, v1 = bbox
    H, W = ff.colors.shape[:2]
    m = block // 2 + 2 + (12 if shape_weight > 0 else 0)
    pu0, pu1, pv0, pv1 = max(u0 - m, 0), min(u1 + m, W), max(v0 - m, 0), min(v1 + m, H)
    inner = (slice(v0 - pv0, v1 - pv0), slice(u0 - pu0, u1 - pu0))
    light = ff.colors[pv0:pv1, pu0:pu1, 0].astype(np.float32) / 255.0
    score = cv2.cornerMinEigenVal(light, block, 3) / 5e-4
    if shape_weight > 0:
        z = ff.points[pv0:pv1, pu0:pu1, 2]
        valid = np.isfinite(z)
        zf = np.where(valid, z, 0.0).astype(np.float32)
        w = valid.astype(np.float32)
        smooth = cv2.GaussianBlur(zf, (0, 0), 1.5) / np.maximum(cv2.GaussianBlur(w, (0, 0), 1.5), 1e-6)
        local = cv2.blur(smooth, (9, 9))
        relief = (smooth - local) * 1000.0
        span = cv2.dilate(zf, np.ones((9, 9), np.uint8)) - cv2.erode(np.where(valid, zf, 1e4).astype(np.float32),
                                                                      np.ones((9, 9), np.uint8))
        relief[(span > 0.02) | ~valid] = 0.0
        score = score + shape_weight * cv2.cornerMinEigenVal(relief.astype(np.float32), block, 3)
    return score[inner]


def surface_normals(ff: FlowFrame, pixels: np.ndarray) -> np.ndarray:
    """Unit normals (M, 3) of the surface at integer ``pixels`` (M, 2), towards the camera: the planes of their
    HCH neighbourhoods, NaN where there is no descriptor. They come with the descriptors, which stay cached in
    ``ff`` for the match that starts from these pixels."""
    slots = describe_pixels(ff, pixels)
    return np.where(ff.cache.ok[slots, None], ff.cache.planes[slots, 3:], np.nan)


def _true_pixels(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.nonzero(mask) looking only inside the box of its true rows and columns (a link's region is a small
    part of the image, and nonzero over the whole of it cost more than the rest of the sampling)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if not len(rows):
        return rows, cols
    vs, us = np.nonzero(mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1])
    return vs + rows[0], us + cols[0]


def sample_markers(ff: FlowFrame, mask: np.ndarray, config: FlowConfig) -> np.ndarray:
    """Invisible markers in ``mask`` (H, W) bool: textured points at least ``spacing_px`` apart (one per grid
    cell, best score first), at most ``max_markers``. Returns (M, 2) int (u, v)."""
    if mask.shape != ff.points.shape[:2]:
        raise ShapeError("mask", f"{ff.points.shape[:2]}", mask.shape)
    vs, us = _true_pixels(mask)
    finite = np.isfinite(ff.points[vs, us, 2])
    vs, us = vs[finite], us[finite]
    if not len(vs):
        return np.zeros((0, 2), dtype=np.int64)
    bbox = (int(us.min()), int(us.max()) + 1, int(vs.min()), int(vs.max()) + 1)
    score = texture_score(ff, bbox, shape_weight=config.shape_weight)[vs - bbox[2], us - bbox[0]]
    keep = score >= max(config.min_texture, config.texture_quality * score.max())
    us, vs, score = us[keep], vs[keep], score[keep]
    if config.refine == "lk" and config.lk_depth_jump_m > 0 and len(us):
        # Lucas-Kanade will not be trusted across depth edges: do not spend markers there.
        half = lk_half_window(ff, config, float(np.nanmedian(ff.points[vs, us, 2])))
        jump = np.empty(len(us))
        HK.depth_range(ff.points, us.astype(np.int64), vs.astype(np.int64), half, jump)
        inside = jump <= config.lk_depth_jump_m
        us, vs, score = us[inside], vs[inside], score[inside]
        if not len(us):
            return np.zeros((0, 2), dtype=np.int64)
    s = config.spacing_px
    cell = (vs // s) * (ff.points.shape[1] // s + 1) + us // s
    order = np.lexsort((-score, cell))  # by cell, best score first
    first = np.ones(len(order), dtype=bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    best = order[first]
    best = best[np.argsort(-score[best])][: config.max_markers]
    return np.stack([us[best], vs[best]], axis=-1).astype(np.int64)
