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


def link_chains(links) -> list[list[str]]:
    """Marker-name chains from link specs (objects with ``from_`` and ``to``): each chain starts at a marker
    that no link ends at and follows the links, e.g. [["R_SHOULDER", "R_ELBOW", "R_WRIST"], [...]]."""
    nxt = {l.from_: l.to for l in links}
    ends = {l.to for l in links}
    chains = []
    for start in [l.from_ for l in links if l.from_ not in ends]:
        chain = [start]
        while chain[-1] in nxt and nxt[chain[-1]] not in chain:
            chain.append(nxt[chain[-1]])
        chains.append(chain)
    return chains


def _side(marker: str) -> str:
    return marker[0].lower() if marker[:2] in ("R_", "L_") else marker.lower()


def arm_angles(positions: np.ndarray, names: list[str], links, twist: dict | None = None) -> dict[str, np.ndarray]:
    """The arm angles twistcap measures, named as in OpenSim's Rajagopal model: ``elbow_flex_<side>`` for every
    chain of three markers (the angle at the middle one) and ``pro_sup_<side>`` for every twist link (its
    cumulative twist from ``twist``, as read by ``read_twist_csv``; relative to the first frame). (T,) degrees,
    NaN where unknown; ``<side>`` is r or l from an R_/L_ marker prefix."""
    T = len(positions)
    out: dict[str, np.ndarray] = {}
    for chain in link_chains(links):
        for k in range(len(chain) - 2):
            a, b, c = (positions[:, names.index(m)] if m in names else np.full((T, 3), np.nan)
                       for m in chain[k:k + 3])
            out[f"elbow_flex_{_side(chain[k + 1])}"] = elbow_flexion_deg(a, b, c)
    for l in links:
        if l.twist and twist and l.name in twist:
            series = np.full(T, np.nan)
            frames = twist[l.name]["frame"].astype(int)
            inside = (frames >= 0) & (frames < T)
            series[frames[inside]] = twist[l.name]["twist"][inside]
            out[f"pro_sup_{_side(l.to)}"] = series
    return out
