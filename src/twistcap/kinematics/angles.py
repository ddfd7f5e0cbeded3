"""Joint angles from marker positions."""

from __future__ import annotations

import numpy as np


def segment_angle_deg(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Angle at ``b`` between b->a and b->c, degrees, for (T, 3) arrays (NaN where any is missing)."""
    u = a - b
    v = c - b
    with np.errstate(invalid="ignore"):
        cos = np.sum(u * v, axis=-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def elbow_flexion_deg(shoulder: np.ndarray, elbow: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """Elbow flexion (0 = straight arm), degrees: 180 minus the angle at the elbow.

    Markers sit on the skin, not at the joint centres, so this is the angle of the marker lines, which
    differs from the anatomical angle by a few degrees depending on where the markers are.
    """
    return 180.0 - segment_angle_deg(shoulder, elbow, wrist)
