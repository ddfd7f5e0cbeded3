"""Link frames and the rigid motion of a link implied by its two markers."""

from __future__ import annotations

import numpy as np

from ..geometry import minimal_rotation, normalize, rigid


def link_motion(from_a: np.ndarray, to_a: np.ndarray, from_b: np.ndarray, to_b: np.ndarray) -> np.ndarray:
    """4x4 motion taking the link (``from`` -> ``to`` markers) at frame a onto its pose at frame b without
    turning it about itself: the minimal rotation of its direction, then the translation of ``from``.

    A surface point p of the link, if the link did not twist, would be at ``T @ [p, 1]`` in frame b.
    """
    R = minimal_rotation(normalize(to_a - from_a), normalize(to_b - from_b))
    return rigid(R, from_b - R @ from_a)


def link_frame(from_pt: np.ndarray, to_pt: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) with columns x_L, y_L, z_L of the link-local frame.

    x_L points from the ``from`` marker to the ``to`` marker; z_L is the viewing direction towards the link
    centre (from the camera, pointing away from it) made orthogonal to x_L; y_L = z_L x x_L. With this frame a
    positive rotation about x_L moves the visible surface (the side facing the camera, at -z_L) towards +y_L:
    for a point r = -z_L, the velocity is x_L x (-z_L) = -(x_L x z_L) = +y_L.
    """
    x = normalize(to_pt - from_pt)
    view = normalize(0.5 * (from_pt + to_pt))  # camera at the origin looks along +view
    z = normalize(view - np.dot(view, x) * x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)
