"""Camera models, projection, depth <-> points, stereo calibration and rectification."""

from .camera import depth_to_points, normalized_coordinates, points_to_depth, project, ray_map, unproject

__all__ = ["depth_to_points", "normalized_coordinates", "points_to_depth", "project", "ray_map", "unproject"]
