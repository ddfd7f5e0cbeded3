"""OpenSim motion file (.mot, the Storage format) of the arm angles twistcap measures: elbow flexion from the
markers and forearm pronation/supination from the twist, named as in OpenSim's Rajagopal full-body model
(``elbow_flex_r``, ``pro_sup_r``, ...). Three markers cannot give OpenSim's inverse kinematics the forearm's
rotation; this file can, as coordinates to prescribe or compare with.

The twist is cumulative from the recording's first frame (twistcap does not know the forearm's anatomical
neutral), so ``pro_sup`` is relative: add the neutral angle of the model if needed. Rows where a value is
missing (a marker lost beyond the filled gaps, or no twist estimate) are left out rather than written as NaN.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_file


def write_mot(path: str | os.PathLike, times: np.ndarray, columns: dict[str, np.ndarray]) -> int:
    """Write ``columns`` (name -> (T,) degrees) against ``times`` (T,) seconds; returns the rows written."""
    times = np.asarray(times, dtype=np.float64)
    if not columns:
        raise InputError("mot: no angles to write")
    data = np.stack([np.asarray(v, dtype=np.float64) for v in columns.values()], axis=1)
    if data.shape[0] != len(times):
        raise InputError(f"mot: {data.shape[0]} angle samples for {len(times)} times")
    keep = np.isfinite(data).all(axis=1) & np.isfinite(times)
    if not keep.any():
        raise InputError("mot: no frame with every angle known")
    path = Path(path)
    with atomic_file(path) as fh:
        fh.write(f"{path.stem}\nversion=1\nnRows={int(keep.sum())}\nnColumns={data.shape[1] + 1}\n"
                 "inDegrees=yes\nendheader\n")
        fh.write("\t".join(["time", *columns]) + "\n")
        for t, row in zip(times[keep], data[keep]):
            fh.write("\t".join([f"{t:.6f}", *(f"{v:.6f}" for v in row)]) + "\n")
    return int(keep.sum())


def read_mot(path: str | os.PathLike) -> tuple[np.ndarray, dict[str, np.ndarray], bool]:
    """Read a .mot / .sto file: (times, {column: values}, in_degrees)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (FileNotFoundError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc.__class__.__name__})") from None
    try:
        end = next(i for i, line in enumerate(lines) if line.strip().lower() == "endheader")
        header = {k.strip(): v.strip() for k, _, v in (line.partition("=") for line in lines[:end]) if _}
        names = lines[end + 1].split("\t")
        values = np.array([[float(v) for v in line.split("\t")] for line in lines[end + 2:] if line.strip()])
    except (StopIteration, IndexError, ValueError):
        raise InputError(f"{path}: malformed OpenSim motion file") from None
    values = values.reshape(-1, len(names))
    return values[:, 0], {n: values[:, k] for k, n in enumerate(names[1:], start=1)}, \
        header.get("inDegrees", "yes").lower() == "yes"
