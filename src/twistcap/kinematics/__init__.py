"""Kinematics over trajectories (T, N, 3) with NaN for missing samples: gap filling, filtering, joint angles."""

from .angles import elbow_flexion_deg, segment_angle_deg
from .gaps import fill_gaps
from .filters import lowpass

__all__ = ["elbow_flexion_deg", "fill_gaps", "lowpass", "segment_angle_deg"]
