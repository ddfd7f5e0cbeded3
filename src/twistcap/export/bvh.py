"""BVH (BioVision hierarchy, for animation tools) export of the tracked arms, with the measured twist.

The skeleton follows the session's links: every chain of links (shoulder -> elbow -> wrist, where one link's
``to`` is the next one's ``from``) becomes a chain of joints under one root between the chains' first markers.
Bone lengths are the median marker distances; the rest pose is a T-pose along X. Each frame, a segment's
orientation is its bone direction with a roll: from palm.csv for a twist link (the link frame turned by the
cumulative twist, so pronation and supination turn the hand), otherwise the plane of the segment and the next
one (the elbow's flexion plane). Positions are centimetres in the lab frame (Y up; conversions in this module
only); rotation channels are Z, X, Y Euler angles in degrees, unwrapped over time. Frames where a marker is
missing repeat the last complete pose (the first complete one before it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError, ShapeError
from ..geometry import normalize
from ..io.atomic import atomic_file
from ..kinematics import link_chains
from .formats import _LAB, camera_to_lab

CM = 100.0
HAND_LENGTH_M = 0.08  # the End Site beyond the last joint (the hand is not tracked)


def _hold_last(x: np.ndarray) -> np.ndarray:
    """Frames with any NaN take the last complete frame (the first complete one before it)."""
    ok = np.isfinite(x.reshape(len(x), -1)).all(axis=1)
    if not ok.any():
        raise InputError("bvh: no frame in which every marker of the skeleton was tracked")
    idx = np.where(ok, np.arange(len(x)), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.argmax(ok))
    return x[idx]


def _roll_from_plane(a: np.ndarray, a_next: np.ndarray) -> np.ndarray:
    """(T, 3) unit vectors normal to each segment and the next (the flexion axis), carried over frames where
    the two are nearly parallel (a straight elbow leaves the plane undefined)."""
    n = np.cross(a, a_next)
    good = np.linalg.norm(n, axis=1) > np.sin(np.radians(5.0))
    out = np.empty_like(a)
    last = None
    first = int(np.argmax(good)) if good.any() else None
    for t in range(len(a)):
        if good[t]:
            last = n[t]
        elif last is None:
            last = n[first] if first is not None else np.cross(a[t], [0.0, 0.0, 1.0] if abs(a[t, 2]) < 0.9
                                                                else [0.0, 1.0, 0.0])
        v = last - (last @ a[t]) * a[t]
        out[t] = v / np.linalg.norm(v)
    return out


def _frames(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotation matrices with columns a, b (made orthogonal to a), a x b."""
    b = normalize(b - np.sum(b * a, axis=1, keepdims=True) * a)
    return np.stack([a, b, np.cross(a, b)], axis=2)


@dataclass(frozen=True)
class BvhJoint:
    name: str
    parent: int  # index into the joint list, -1 for the root
    offset: np.ndarray  # (3,) centimetres in the parent's rest frame
    end_site: np.ndarray | None  # (3,) centimetres, for joints that end a chain


def write_bvh(path: str | os.PathLike, trajectories: np.ndarray, names: list[str], fps: float,
              chains: list[list[str]], palms: dict[tuple[str, str], np.ndarray] | None = None) -> None:
    """Write the chains' markers (``trajectories`` (T, N, 3) metres, camera frame) as a BVH skeleton.

    ``palms`` maps a (from, to) marker pair to its (T, 3, 3) hand frames (camera frame, x along the link;
    NaN where unknown) from palm.csv; such a segment rolls with them.
    """
    x = np.asarray(trajectories, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or x.shape[1] != len(names):
        raise ShapeError("trajectories", f"(T, {len(names)}, 3)", x.shape)
    if not chains or any(len(c) < 2 for c in chains) or len(chains) > 2:
        raise InputError("bvh: needs one or two chains of links (e.g. shoulder -> elbow -> wrist on each side)")
    for m in {m for c in chains for m in c}:
        if m not in names:
            raise InputError(f"bvh: marker {m} of the links is not in markers.csv")
    if not fps > 0:
        raise InputError(f"bvh: frame rate must be positive, got {fps}")
    palms = palms or {}
    used = [m for c in chains for m in c]
    P = _hold_last(camera_to_lab(x[:, [names.index(m) for m in used]]) * CM)  # (T, M, 3) centimetres, lab
    pos = {m: P[:, k] for k, m in enumerate(used)}
    T = len(P)
    starts = [pos[c[0]] for c in chains]
    root_pos = np.mean(starts, axis=0)
    if len(chains) == 2:
        x_r = normalize(starts[1] - starts[0])
        G_root = _frames(x_r, np.tile([0.0, 1.0, 0.0], (T, 1)))  # Y up, orthogonalised
        half_width = 0.5 * float(np.median(np.linalg.norm(starts[1] - starts[0], axis=1)))
    else:
        G_root = np.tile(np.eye(3), (T, 1, 1))
        half_width = 0.0
    joints = [BvhJoint("Root", -1, np.zeros(3), None)]
    rotations = [G_root]  # global rotation of each joint, (T, 3, 3)
    for k, chain in enumerate(chains):
        s = -1.0 if (len(chains) == 2 and k == 0) else 1.0  # rest pose: the first chain along -X, the other +X
        R0 = np.array([[s, 0.0, 0.0], [0.0, s, 0.0], [0.0, 0.0, 1.0]])  # rest frame: bone axis, roll, a x roll
        parent, G_parent = 0, G_root
        offset = np.array([s * half_width, 0.0, 0.0])
        for j, marker in enumerate(chain):
            last = j == len(chain) - 1
            if not last:
                a = normalize(pos[chain[j + 1]] - pos[marker])
                palm = palms.get((marker, chain[j + 1]))
                if palm is not None:
                    palm_lab = _hold_last(np.einsum("ij,tjk->tik", _LAB, palm))
                    b = palm_lab[:, :, 1]
                elif j + 2 < len(chain):
                    b = _roll_from_plane(a, normalize(pos[chain[j + 2]] - pos[chain[j + 1]]))
                else:
                    b = _roll_from_plane(a, np.tile([0.0, 1.0, 0.0], (T, 1)))
                G = np.einsum("tij,kj->tik", _frames(a, b), R0)  # rest frame -> current frame
                length = float(np.median(np.linalg.norm(pos[chain[j + 1]] - pos[marker], axis=1)))
            else:
                G = G_parent  # the hand keeps the forearm's orientation (the wrist is not tracked)
                length = 0.0
            joints.append(BvhJoint(marker, parent, offset, np.array([s * HAND_LENGTH_M * CM, 0.0, 0.0])
                                   if last else None))
            rotations.append(G)
            parent, G_parent = len(joints) - 1, G
            offset = np.array([s * length, 0.0, 0.0])
    # Local rotations (parent^T global) as Z, X, Y Euler angles; the root's is global.
    channels = [root_pos]
    for i, jt in enumerate(joints):
        local = rotations[i] if jt.parent < 0 else np.einsum("tji,tjk->tik", rotations[jt.parent], rotations[i])
        euler = Rotation.from_matrix(local).as_euler("ZXY", degrees=True)
        channels.append(np.degrees(np.unwrap(np.radians(euler), axis=0)))
    motion = np.concatenate(channels, axis=1)
    with atomic_file(Path(path)) as fh:
        fh.write("HIERARCHY\n")
        _write_joint(fh, joints, 0, 0)
        fh.write(f"MOTION\nFrames: {T}\nFrame Time: {1.0 / fps:.8f}\n")
        for row in motion:
            fh.write(" ".join(f"{v:.4f}" for v in row) + "\n")


def _write_joint(fh, joints: list[BvhJoint], i: int, depth: int) -> None:
    pad = "  " * depth
    jt = joints[i]
    fh.write(f"{pad}{'ROOT' if jt.parent < 0 else 'JOINT'} {jt.name}\n{pad}{{\n")
    fh.write(f"{pad}  OFFSET {jt.offset[0]:.4f} {jt.offset[1]:.4f} {jt.offset[2]:.4f}\n")
    if jt.parent < 0:
        fh.write(f"{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n")
    else:
        fh.write(f"{pad}  CHANNELS 3 Zrotation Xrotation Yrotation\n")
    for k, child in enumerate(joints):
        if child.parent == i:
            _write_joint(fh, joints, k, depth + 1)
    if jt.end_site is not None:
        e = jt.end_site
        fh.write(f"{pad}  End Site\n{pad}  {{\n{pad}    OFFSET {e[0]:.4f} {e[1]:.4f} {e[2]:.4f}\n{pad}  }}\n")
    fh.write(f"{pad}}}\n")


def read_bvh(path: str | os.PathLike) -> dict:
    """Parse a BVH file written by :func:`write_bvh` (or any with ZXY rotation channels) and run its forward
    kinematics. Returns {"fps", "names", "positions": {joint: (T, 3) cm, lab}, "rotations": {joint: (T, 3, 3)},
    "end_sites": {joint: (T, 3) cm}}."""
    path = Path(path)
    try:
        tokens = path.read_text().split()
    except (FileNotFoundError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read BVH ({exc.__class__.__name__})") from None
    joints: list[dict] = []
    stack: list[int] = []
    i = 0
    try:
        while tokens[i] != "MOTION":
            tok = tokens[i]
            if tok in ("ROOT", "JOINT"):
                joints.append({"name": tokens[i + 1], "parent": stack[-1] if stack else -1, "end": None})
                i += 2
            elif tok == "End":
                off = np.array([float(t) for t in tokens[i + 4:i + 7]])
                joints[stack[-1]]["end"] = off
                i += 8  # End Site { OFFSET x y z }
            elif tok == "{":
                stack.append(len(joints) - 1)
                i += 1
            elif tok == "}":
                stack.pop()
                i += 1
            elif tok == "OFFSET":
                joints[stack[-1]]["offset"] = np.array([float(t) for t in tokens[i + 1:i + 4]])
                i += 4
            elif tok == "CHANNELS":
                n = int(tokens[i + 1])
                joints[stack[-1]]["channels"] = tokens[i + 2:i + 2 + n]
                i += 2 + n
            else:
                i += 1
        frames = int(tokens[i + 2])
        frame_time = float(tokens[i + 5])
        values = np.array([float(t) for t in tokens[i + 6:]]).reshape(frames, -1)
    except (IndexError, ValueError, KeyError):
        raise InputError(f"{path}: malformed BVH") from None
    col = 0
    positions, rotations, end_sites = {}, {}, {}
    for jt in joints:
        ch = jt["channels"]
        block = values[:, col:col + len(ch)]
        col += len(ch)
        rot_names = [c[0] for c in ch if c.endswith("rotation")]
        rot_cols = [k for k, c in enumerate(ch) if c.endswith("rotation")]
        local = Rotation.from_euler("".join(rot_names), block[:, rot_cols], degrees=True).as_matrix()
        if jt["parent"] < 0:
            trans = block[:, [ch.index(c) for c in ("Xposition", "Yposition", "Zposition")]]
            G, p = local, trans + jt["offset"]
        else:
            parent = joints[jt["parent"]]["name"]
            Gp = rotations[parent]
            G = np.einsum("tij,tjk->tik", Gp, local)
            p = positions[parent] + np.einsum("tij,j->ti", Gp, jt["offset"])
        positions[jt["name"]], rotations[jt["name"]] = p, G
        if jt["end"] is not None:
            end_sites[jt["name"]] = p + np.einsum("tij,j->ti", G, jt["end"])
    return {"fps": 1.0 / frame_time, "names": [j["name"] for j in joints], "positions": positions,
            "rotations": rotations, "end_sites": end_sites}
