"""Exports of marker trajectories: C3D (biomechanics), TRC (OpenSim), CSV, and a BVH skeleton with the measured
twist (animation), and an OpenSim motion file of elbow flexion and pronation/supination. Each writer has a reader for round-trip tests. Unit and axis conversions happen only here: the lab frame of the files is the camera
frame turned so that Y points up (X right, Y up, Z towards the camera: (x, -y, -z) of the camera frame)."""

from ..kinematics import link_chains
from .bvh import read_bvh, write_bvh
from .mot import read_mot, write_mot
from .formats import (camera_to_lab, lab_to_camera, read_c3d, read_csv_wide, read_trc, write_c3d, write_csv_wide,
                      write_trc)

__all__ = ["camera_to_lab", "lab_to_camera", "link_chains", "read_bvh", "read_c3d", "read_mot", "write_bvh",
           "write_mot", "read_csv_wide", "read_trc", "write_c3d",
           "write_csv_wide", "write_trc"]
