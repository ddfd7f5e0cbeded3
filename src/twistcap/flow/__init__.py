"""Invisible markers: HCH descriptors, matching and 3D flow; a dense optical-flow baseline."""

from .hch import FlowFrame, hch_descriptors, histogram_distance, prepare_frame
from .match import dis_flow, hch_flow, sample_markers, surface_normals

__all__ = ["FlowFrame", "dis_flow", "hch_descriptors", "hch_flow", "histogram_distance", "prepare_frame",
           "sample_markers", "surface_normals"]
