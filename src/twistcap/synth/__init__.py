"""Procedural RGB-D (and stereo) scenes of a person's arms with exact ground truth."""

from .generate import build_motion, synth_camera, synthesize, tracking_config
from .motion import ArmTrajectory, SceneMotion, motion_from_c3d, motion_from_csv, parametric_motion
from .render import Primitive, render
from .scene import SceneModel
from .truth import SynthTruth

__all__ = ["ArmTrajectory", "Primitive", "SceneModel", "SceneMotion", "SynthTruth", "build_motion",
           "motion_from_c3d", "motion_from_csv", "parametric_motion", "render", "synth_camera", "synthesize",
           "tracking_config"]

from .warp import rotation_about, warp_frame  # noqa: E402

__all__ += ["rotation_about", "warp_frame"]
