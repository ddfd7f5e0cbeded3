"""Invisible markers: HCH descriptors, matching and 3D flow; a dense optical-flow baseline."""

from .hch import FlowFrame, hch_descriptors, histogram_distance, prepare_frame
from .dis import dis_flow
from .match import hch_flow
from .sample import sample_markers, surface_normals, texture_score

__all__ = ["FlowFrame", "dis_flow", "hch_descriptors", "hch_flow", "histogram_distance", "prepare_frame",
           "sample_markers", "surface_normals", "texture_score"]
