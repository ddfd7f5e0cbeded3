"""Colour markers: HSV segmentation, labelling, 3D centroids and the predictive tracker."""

from .baseline import FullFrameDetector
from .centroid import fit_sphere_known_radius, marker_position
from .tracker import MarkerTracker, colour_groups, located

__all__ = ["FullFrameDetector", "MarkerTracker", "colour_groups", "fit_sphere_known_radius", "located",
           "marker_position"]
