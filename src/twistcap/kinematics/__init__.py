"""Kinematics over trajectories (T, N, 3) with NaN for missing samples: gap filling, filtering, joint angles."""

from .angles import arm_angles, elbow_flexion_deg, link_chains, segment_angle_deg
from .gaps import fill_gaps
from .filters import lowpass

__all__ = ["arm_angles", "elbow_flexion_deg", "fill_gaps", "link_chains", "lowpass", "segment_angle_deg"]
