"""A whole recording's twist carried to the ``to`` end with the profile learnt by the end of it.

Frame by frame, the twist measured on the middle of a forearm is carried to the wrist with the twist profile
learnt so far (:class:`twistcap.twist.tracker.LimbModel`), which starts rigid and counts a slope only once it
stands out of the fits' scatter. A forearm whose skin turns less at the elbow than at the wrist is therefore read
short over the first seconds (0.79-0.94 of the wrist's rate over the first 2 s at 1.8 m, docs/history.md). When
the whole recording is at hand (``run``), every frame is read again with the profile as the last frame knows it
(``settled_rho``: the limb's, kept while the link is lost and found again, and without the prior that only starts
it): every rate is rescaled from the profile it was carried with to the final one, and the cumulative twist, the
proximal twist and the hand's orientation follow. On a rigid limb the final profile is rigid and the figures
change only where a profile was briefly believed.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Sequence

import numpy as np

from ..geometry import axis_angle_matrix
from .tracker import TwistEstimate, mean_share, profile_beta

MIN_SHARE = 0.05  # a final profile that puts less of the wrist's twist than this at the flows is not carried


def _final_rho(estimates: Sequence[TwistEstimate]) -> float:
    """The settled profile slope of the last frame with an increment (NaN: the link never had one)."""
    return next((e.settled_rho for e in reversed(estimates) if np.isfinite(e.settled_rho)), float("nan"))


def with_final_profile(estimates: Sequence[TwistEstimate]) -> list[TwistEstimate]:
    """One link's estimates of a whole recording (in frame order), every rate carried to the ``to`` end with the
    profile the recording ended with (see the module docstring)."""
    out = list(estimates)
    final = _final_rho(out)
    offset = 0.0  # degrees: the corrected cumulative twist minus the frame-by-frame one
    for k, e in enumerate(out):
        rate = e.rate_deg
        beta_half = profile_beta(final, 0.5) if np.isfinite(final) else e.profile_beta
        if np.isfinite(e.profile_rho) and np.isfinite(final):
            final_share = mean_share(final, e.mean_fraction)
            if np.isfinite(rate) and final_share > MIN_SHARE:  # (a profile with ~no twist at the flows: no reading)
                ratio = mean_share(e.profile_rho, e.mean_fraction) / final_share
                offset += rate * (ratio - 1.0)
                rate = rate * ratio
        twist = e.twist_deg + offset
        palm = e.palm
        if offset and np.isfinite(palm).all():
            palm = axis_angle_matrix(palm[:, 0], math.radians(offset)) @ palm  # x runs along the link
        direction = e.direction if not np.isfinite(rate) else (0 if abs(rate) < 0.1 else int(np.sign(rate)))
        out[k] = replace(e, rate_deg=rate, twist_deg=twist, direction=direction, palm=palm,
                         proximal_twist_deg=twist * (1.0 - beta_half), profile_beta=beta_half)
    return out


__all__ = ["with_final_profile"]
