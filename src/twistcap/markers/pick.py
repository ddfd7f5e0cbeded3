"""``twistcap pick-colors``: propose HSV ranges for the saturated blobs of one frame.

Saturated, reasonably bright pixels are labelled into blobs; blobs whose median hues lie close are one
colour. Each colour's range is its hue spread widened by a margin, with S and V lower bounds below what
was seen (so shading and lighting changes stay inside). Markers are named left to right; blobs that
share a colour get ``initial_px`` so the tracker can tell them apart in the first frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class BlobColor:
    u: float
    v: float
    area: int
    hue: float  # circular median, OpenCV units
    hue_lo: float  # 5th / 95th percentile, relative to the median
    hue_hi: float
    sat_lo: float
    val_lo: float


def _circular_stats(h: np.ndarray) -> tuple[float, float, float]:
    angles = h.astype(np.float64) * (2 * np.pi / 180.0)
    centre = (np.arctan2(np.sin(angles).mean(), np.cos(angles).mean()) * 180.0 / (2 * np.pi)) % 180.0
    rel = (h - centre + 90.0) % 180.0 - 90.0
    return float(centre + np.median(rel)) % 180.0, float(np.percentile(rel, 5)), float(np.percentile(rel, 95))


def find_color_blobs(color: np.ndarray, *, min_saturation: int = 110, min_value: int = 90,
                     min_area: int = 25) -> list[BlobColor]:
    """Saturated blobs of an (H, W, 3) uint8 RGB image, largest first."""
    hsv = cv2.cvtColor(color, cv2.COLOR_RGB2HSV)
    mask = cv2.inRange(hsv, np.array([0, min_saturation, min_value], np.uint8), np.array([179, 255, 255], np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    # Blobs of one colour touching blobs of another would merge: split the mask along hue edges.
    hue = hsv[..., 0].astype(np.int16)
    edge = np.zeros(mask.shape, bool)
    for dy, dx in ((0, 1), (1, 0)):
        a, b = hue[: hue.shape[0] - dy, : hue.shape[1] - dx], hue[dy:, dx:]
        d = np.abs(a - b)
        jump = np.minimum(d, 180 - d) > 12
        edge[: hue.shape[0] - dy, : hue.shape[1] - dx] |= jump
    mask[edge] = 0
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=4)
    blobs = []
    for k in range(1, n):
        area = int(stats[k, cv2.CC_STAT_AREA])
        if area < min_area:
            continue
        pix = hsv[labels == k]
        centre, lo, hi = _circular_stats(pix[:, 0])
        blobs.append(BlobColor(float(centroids[k, 0]), float(centroids[k, 1]), area, centre, lo, hi,
                               float(np.percentile(pix[:, 1], 5)), float(np.percentile(pix[:, 2], 5))))
    return sorted(blobs, key=lambda b: -b.area)


def propose_markers(blobs: list[BlobColor], *, hue_margin: float = 4.0, hue_join: float = 4.0,
                    max_markers: int = 16) -> list[dict]:
    """Marker entries (``name``, ``hsv_low``, ``hsv_high``, optional ``initial_px``) for a starter config."""
    blobs = blobs[:max_markers]
    colours: list[list[BlobColor]] = []
    for b in blobs:
        for group in colours:
            d = abs((b.hue - group[0].hue + 90.0) % 180.0 - 90.0)
            if d <= hue_join:
                group.append(b)
                break
        else:
            colours.append([b])
    entries = []
    for group in colours:
        ref = group[0].hue
        rel = [((b.hue - ref + 90.0) % 180.0 - 90.0) for b in group]
        lo = min(r + b.hue_lo for r, b in zip(rel, group)) - hue_margin
        hi = max(r + b.hue_hi for r, b in zip(rel, group)) + hue_margin
        hsv_low = [int(np.floor(ref + lo)) % 180, int(max(60, min(b.sat_lo for b in group) - 40)),
                   int(max(30, min(b.val_lo for b in group) - 60))]
        hsv_high = [int(np.ceil(ref + hi)) % 180, 255, 255]
        for b in group:
            entry = {"hsv_low": hsv_low, "hsv_high": hsv_high, "_u": b.u}
            if len(group) > 1:
                entry["initial_px"] = [round(b.u, 1), round(b.v, 1)]
            entries.append(entry)
    entries.sort(key=lambda e: e["_u"])
    for i, e in enumerate(entries, start=1):
        e.pop("_u")
        e["name"] = f"M{i}"
    return [{"name": e["name"], **{k: v for k, v in e.items() if k != "name"}} for e in entries]


def starter_config(entries: list[dict], source: str) -> str:
    from .._configload import to_toml

    head = (f"# Starter marker configuration proposed by `twistcap pick-colors` from {source}.\n"
            "# Rename the markers, check the ranges, then add links, e.g.:\n"
            "#   [[link]]\n#   name = \"R_FOREARM\"\n#   from = \"R_ELBOW\"\n#   to = \"R_WRIST\"\n#   twist = true\n"
            "# Set marker_radius_m to the radius of your markers to correct the surface-centroid bias.\n")
    return head + to_toml({"marker": entries})
