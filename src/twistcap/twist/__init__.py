"""Twist about a link: link frames, flow selection, the paper's voting rule and the measured angle."""

from .estimate import TwistFit, fit_twist, kabsch, vote
from .link import link_frame, link_motion
from .select import link_region
from .tracker import LinkTwist, TwistEstimate

__all__ = ["LinkTwist", "TwistEstimate", "TwistFit", "fit_twist", "kabsch", "link_frame", "link_motion",
           "link_region", "vote"]
