"""Rotation helpers and the twist definition shared by the renderer, the estimators and evaluation.

Twist definition (docs/conventions.md): the increment at frame t is the signed angle, about the link
axis at t (right-hand rule), from the material reference direction at t-1 carried along the minimal
rotation that takes the axis at t-1 onto the axis at t, to the reference direction at t. The cumulative
twist is the sum of increments from frame 0.
"""

from __future__ import annotations

import math

import numpy as np

_EPS = 1e-12


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """Unit vectors along ``axis``; zero vectors become NaN."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape == (3,):  # one vector, the per-frame case: scalar arithmetic, the same sums as the array path
        n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        return v / n if n > _EPS else np.full(3, np.nan)
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > _EPS, v / n, np.nan)


def axis_angle_matrix(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation matrices (..., 3, 3) for unit ``axis`` (..., 3) and ``angle`` (...) radians (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    if axis.shape == (3,) and np.ndim(angle) == 0:
        return _axis_angle_matrix3(float(axis[0]), float(axis[1]), float(axis[2]), float(angle))
    angle = np.asarray(angle, dtype=np.float64)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    c, s = np.cos(angle), np.sin(angle)
    C = 1 - c
    R = np.empty(np.broadcast_shapes(axis.shape[:-1], angle.shape) + (3, 3))
    R[..., 0, 0] = c + x * x * C
    R[..., 0, 1] = x * y * C - z * s
    R[..., 0, 2] = x * z * C + y * s
    R[..., 1, 0] = y * x * C + z * s
    R[..., 1, 1] = c + y * y * C
    R[..., 1, 2] = y * z * C - x * s
    R[..., 2, 0] = z * x * C - y * s
    R[..., 2, 1] = z * y * C + x * s
    R[..., 2, 2] = c + z * z * C
    return R


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) of least angle taking unit vector ``a`` onto unit vector ``b``.

    Antiparallel inputs get a half turn about an arbitrary perpendicular axis.
    """
    a = normalize(a)
    b = normalize(b)
    if a.shape == b.shape == (3,):
        return _minimal_rotation3(a, b)
    cross = np.cross(a, b)
    sin = np.linalg.norm(cross, axis=-1)
    cos = np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)
    angle = np.arctan2(sin, cos)
    axis = np.where((sin > 1e-12)[..., None], cross / np.maximum(sin, 1e-300)[..., None], _any_perpendicular(a))
    return axis_angle_matrix(axis, angle)


def _axis_angle_matrix3(x: float, y: float, z: float, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    C = 1 - c
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def _minimal_rotation3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`minimal_rotation` of two unit 3-vectors in scalar arithmetic (it runs several times per frame
    and link, where NumPy's per-call overhead cost more than the arithmetic)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    sin = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    cos = min(max(a0 * b0 + a1 * b1 + a2 * b2, -1.0), 1.0)
    if sin > 1e-12:
        axis = (c0 / sin, c1 / sin, c2 / sin)
    else:
        axis = tuple(_any_perpendicular(a))
    return _axis_angle_matrix3(*axis, math.atan2(sin, cos))


def _any_perpendicular(a: np.ndarray) -> np.ndarray:
    helper = np.where((np.abs(a[..., 0]) < 0.9)[..., None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    return normalize(np.cross(a, helper))


def signed_angle(a: np.ndarray, b: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Signed angle (radians) from ``a`` to ``b`` about ``axis`` (right-hand rule), after projecting
    both onto the plane perpendicular to ``axis``."""
    axis = normalize(axis)
    a = a - np.sum(a * axis, axis=-1, keepdims=True) * axis
    b = b - np.sum(b * axis, axis=-1, keepdims=True) * axis
    return np.arctan2(np.sum(np.cross(a, b) * axis, axis=-1), np.sum(a * b, axis=-1))


def transport(axes: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Carry ``reference`` along a sequence of axes by minimal rotations (parallel transport).

    Parameters
    ----------
    axes : (T, 3)
        Unit axis per frame.
    reference : (3,)
        Direction at frame 0 (projected perpendicular to ``axes[0]``).

    Returns
    -------
    (T, 3)
        Unit directions perpendicular to each axis, with zero twist by the definition above.
    """
    axes = normalize(axes)
    out = np.empty_like(axes)
    ref = reference - np.dot(reference, axes[0]) * axes[0]
    out[0] = ref / np.linalg.norm(ref)
    for t in range(1, len(axes)):
        out[t] = minimal_rotation(axes[t - 1], axes[t]) @ out[t - 1]
        out[t] -= np.dot(out[t], axes[t]) * axes[t]
        out[t] /= np.linalg.norm(out[t])
    return out


def twist_increments(axes: np.ndarray, references: np.ndarray) -> np.ndarray:
    """Twist increment per frame (radians, (T,), first = 0) of a material reference direction.

    Parameters
    ----------
    axes : (T, 3)
        Link axis per frame (need not be unit).
    references : (T, 3)
        Material reference direction per frame (any vector not parallel to the axis).
    """
    axes = normalize(axes)
    out = np.zeros(len(axes))
    carried = np.einsum("tij,tj->ti", minimal_rotation(axes[:-1], axes[1:]), references[:-1])
    out[1:] = signed_angle(carried, references[1:], axes[1:])
    return out


def frame_from_axis(axis: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Right-handed rotation matrix (..., 3, 3) with columns x = axis, y = reference made
    perpendicular, z = x cross y."""
    x = normalize(axis)
    y = normalize(reference - np.sum(reference * x, axis=-1, keepdims=True) * x)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transforms from rotations (..., 3, 3) and translations (..., 3)."""
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (3, 3)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def swing_twist_angle(R: np.ndarray, axis: np.ndarray) -> float:
    """Twist angle (radians) of rotation ``R`` about unit ``axis`` in the swing-twist split R = S T.

    Equal to the twist increment of the definition above when a body rotates by R between two frames
    and ``axis`` is its axis at the first frame.
    """
    # 2 atan2(v . a, w) for the quaternion (w, v), from R directly: 4 w v is R's skew part and 4 w^2 is
    # 1 + trace(R) (rotations below a half turn, w > 0).
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(2.0 * np.arctan2(skew @ axis, 1.0 + R[0, 0] + R[1, 1] + R[2, 2]))
