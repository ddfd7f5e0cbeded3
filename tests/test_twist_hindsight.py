"""A whole recording's twist read again with the profile the recording ended with (twist.hindsight)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from twistcap.geometry import axis_angle_matrix
from twistcap.twist.hindsight import with_final_profile
from twistcap.twist.tracker import TwistEstimate, mean_share, profile_beta

MEAN_FRACTION = 0.55


def causal_estimates(true_rates, rhos, palm0=np.eye(3)):
    """What the frame-by-frame tracker reports for a limb whose wrist turns by ``true_rates`` (deg/frame), when
    it carries each frame's twist from the flows' mean position with the slopes ``rhos`` learnt so far, and the
    limb's true slope is the one the recording ends with; a NaN slope: the link had no increment that frame."""
    truth = [r for r in rhos if np.isfinite(r)][-1]
    out, twist, palm = [], 0.0, palm0
    for rate, rho in zip(true_rates, rhos):
        tracked = np.isfinite(rho)
        read = rate * mean_share(truth, MEAN_FRACTION) / mean_share(rho, MEAN_FRACTION) if tracked else np.nan
        if tracked:
            twist += read
            palm = axis_angle_matrix(palm[:, 0], math.radians(read)) @ palm
        out.append(TwistEstimate("R_FOREARM", int(np.sign(read)) if tracked else 0, read, twist, 100, 1.0, read, 0.2,
                                 palm.copy(), np.zeros(3), proximal_twist_deg=twist * (1 - profile_beta(rho, 0.5)),
                                 profile_beta=profile_beta(rho, 0.5), link_length_m=0.26, profile_rho=rho,
                                 mean_fraction=MEAN_FRACTION if tracked else np.nan, settled_rho=rho))
    return out


def test_early_frames_read_with_the_profile_learnt_by_the_end():
    """A profile learnt over the first 60 frames (slope from 0 to that of a skin with no twist at the elbow)
    read the wrist short there; read again, every frame gives the wrist's rate."""
    true_rho = 1.0 / MEAN_FRACTION  # beta = 1 from the flows' mean position: no twist at the elbow
    true = 3.0 * np.sin(np.arange(120) / 10.0)
    rhos = np.minimum(np.arange(120) / 60.0, 1.0) * true_rho
    causal = causal_estimates(true, rhos)
    assert abs(causal[10].rate_deg) < 0.8 * abs(true[10])  # the premise: read short while learning
    fixed = with_final_profile(causal)
    np.testing.assert_allclose([e.rate_deg for e in fixed], true, atol=1e-9)
    np.testing.assert_allclose([e.twist_deg for e in fixed], np.cumsum(true), atol=1e-9)
    elbow_share = 1.0 - profile_beta(true_rho, 0.5)  # the proximal twist's convention: beta seen from mid-link
    assert elbow_share < 0.06
    np.testing.assert_allclose([e.proximal_twist_deg for e in fixed], np.cumsum(true) * elbow_share, atol=1e-9)
    # the hand frame turned about the link (its x) by the corrected twist, the x column kept
    for e, f in zip(causal, fixed):
        np.testing.assert_allclose(f.palm[:, 0], e.palm[:, 0], atol=1e-12)
        angle = math.degrees(math.atan2(np.cross(e.palm[:, 1], f.palm[:, 1]) @ e.palm[:, 0], e.palm[:, 1] @ f.palm[:, 1]))
        assert angle == pytest.approx(f.twist_deg - e.twist_deg, abs=1e-9)


def test_the_profile_is_the_limbs_across_a_loss_and_a_rigid_limb_is_left_alone():
    """The profile is a property of the limb (LimbModel keeps it while the link is lost): every stretch is read
    with the slope the recording ended with. A recording that ends rigid (the significance test) undoes a slope
    believed for a while."""
    true = np.full(40, 2.0)
    rhos = np.r_[np.linspace(0.0, 1.5, 20), [np.nan], np.full(10, 1.5), np.linspace(1.5, 1.2, 9)]
    fixed = with_final_profile(causal_estimates(true, rhos))
    rates = np.array([e.rate_deg for e in fixed])
    np.testing.assert_allclose(rates[:20], 2.0, atol=1e-9)
    assert np.isnan(rates[20])
    np.testing.assert_allclose(rates[21:], 2.0, atol=1e-9)
    assert fixed[-1].twist_deg == pytest.approx(2.0 * 39, abs=1e-9)
    believed = causal_estimates(true, np.r_[np.linspace(0.0, 0.8, 30), np.zeros(10)])
    np.testing.assert_allclose([e.rate_deg for e in with_final_profile(believed)], 2.0, atol=1e-9)
    rigid = causal_estimates(true, np.zeros(40))
    assert [e.rate_deg for e in with_final_profile(rigid)] == [e.rate_deg for e in rigid]


def test_the_final_profile_is_the_settled_one():
    """The last increment's settled slope (without the starting prior) is the one the recording is read with."""
    causal = causal_estimates(np.full(10, 2.0), np.full(10, 1.0))
    causal[-1] = replace(causal[-1], settled_rho=1.6)
    causal.append(replace(causal[-1], profile_rho=np.nan, settled_rho=np.nan, rate_deg=np.nan))  # no increment
    fixed = with_final_profile(causal)
    share = mean_share(1.0, MEAN_FRACTION) / mean_share(1.6, MEAN_FRACTION)
    np.testing.assert_allclose([e.rate_deg for e in fixed[:-1]], 2.0 * share, atol=1e-9)
    assert fixed[-1].proximal_twist_deg == pytest.approx(fixed[-1].twist_deg * (1 - profile_beta(1.6, 0.5)))
