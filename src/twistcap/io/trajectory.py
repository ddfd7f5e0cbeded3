"""Camera trajectories: the ``.log`` format of Redwood / Open3D / augmented ICL-NUIM.

Each entry is a line ``i j k`` (metadata) followed by four lines of a 4x4 camera-to-world matrix.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def read_trajectory_log(path: str | Path) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses, in file order."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if len(lines) % 5:
        raise InputError(f"{path}: expected blocks of 5 lines (metadata + 4x4 matrix), got {len(lines)} lines")
    poses = []
    for b in range(0, len(lines), 5):
        try:
            m = np.array([[float(x) for x in row] for row in lines[b + 1:b + 5]])
        except ValueError:
            raise InputError(f"{path}:{b + 2}: matrix rows must be numbers") from None
        if m.shape != (4, 4):
            raise InputError(f"{path}:{b + 2}: expected a 4x4 matrix")
        poses.append(m)
    return np.stack(poses)
