"""C3D, TRC and wide CSV writers and readers for (T, N, 3) trajectories in metres (camera frame)."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from ..errors import InputError, ShapeError
from ..io.atomic import atomic_file

_LAB = np.diag([1.0, -1.0, -1.0])  # camera (x right, y down, z forward) -> lab (X right, Y up, Z to the camera)


def camera_to_lab(points: np.ndarray) -> np.ndarray:
    """(…, 3) camera-frame points -> lab frame (a half turn about x: right-handed, Y up)."""
    return np.asarray(points) @ _LAB.T


def lab_to_camera(points: np.ndarray) -> np.ndarray:
    return np.asarray(points) @ _LAB.T


def _check(trajectories: np.ndarray, names: list[str]) -> np.ndarray:
    x = np.asarray(trajectories, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ShapeError("trajectories", "(T, N, 3)", x.shape)
    if x.shape[1] != len(names):
        raise ShapeError("names", f"{x.shape[1]} marker names", len(names))
    return x


def write_c3d(path: str | os.PathLike, trajectories: np.ndarray, names: list[str], fps: float) -> None:
    """C3D (ezc3d): millimetres in the lab frame; missing samples have residual -1 (the C3D convention)."""
    import ezc3d

    x = _check(trajectories, names)
    path = Path(path)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(fps)]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(names)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    lab = camera_to_lab(x) * 1000.0
    pts = np.ones((4, x.shape[1], x.shape[0]))
    pts[:3] = np.transpose(np.nan_to_num(lab, nan=0.0), (2, 1, 0))
    c["data"]["points"] = pts
    residuals = np.where(np.isfinite(lab).all(axis=2).T, 0.0, -1.0)[None]
    c["data"]["meta_points"] = {"residuals": residuals, "camera_masks": np.zeros((7, x.shape[1], x.shape[0]), bool)}
    tmp = path.with_name(path.name + ".tmp.c3d")
    c.write(str(tmp))
    os.replace(tmp, path)


def read_c3d_points(path: str | os.PathLike) -> tuple[np.ndarray, list[str], float]:
    """Any C3D's points as stored: (T, N, 3) metres in the file's own lab frame, NaN where the residual says
    the sample is missing; the labels as written; the point rate."""
    import ezc3d

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    try:
        c = ezc3d.c3d(str(path))
        p = c["parameters"]["POINT"]
        names = [str(n) for n in p["LABELS"]["value"]]
        fps = float(np.asarray(p["RATE"]["value"]).ravel()[0])
        units = str(np.asarray(p["UNITS"]["value"]).ravel()[0]).strip().lower() if "UNITS" in p else "mm"
        data = np.transpose(np.asarray(c["data"]["points"][:3], dtype=np.float64), (2, 1, 0))
        res = np.asarray(c["data"]["meta_points"]["residuals"])[0].T
    except Exception as exc:  # ezc3d raises plain RuntimeError/ValueError (or worse) on corrupt files
        raise InputError(f"{path}: cannot read C3D ({type(exc).__name__}: {exc})") from None
    data *= 0.001 if units == "mm" else 1.0
    data[res < 0] = np.nan
    return data, names, fps


def read_c3d(path: str | os.PathLike) -> tuple[np.ndarray, list[str], float]:
    """Read a C3D written by :func:`write_c3d` (or any C3D with Y up): camera-frame metres, NaN where missing."""
    data, names, fps = read_c3d_points(path)
    return lab_to_camera(data), names, fps


def write_trc(path: str | os.PathLike, trajectories: np.ndarray, names: list[str], fps: float) -> None:
    """OpenSim TRC (PathFileType 4): millimetres in the lab frame (Y up); missing samples left empty."""
    x = camera_to_lab(_check(trajectories, names)) * 1000.0
    T, N, _ = x.shape
    with atomic_file(path, newline="") as fh:
        fh.write(f"PathFileType\t4\t(X/Y/Z)\t{Path(path).name}\n")
        fh.write("DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n")
        fh.write(f"{fps:g}\t{fps:g}\t{T}\t{N}\tmm\t{fps:g}\t1\t{T}\n")
        fh.write("Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t\n")
        fh.write("\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(N)) + "\n\n")
        for t in range(T):
            vals = ["" if not np.isfinite(v) else f"{v:.4f}" for v in x[t].ravel()]
            fh.write(f"{t + 1}\t{t / fps:.6f}\t" + "\t".join(vals) + "\n")


def read_trc(path: str | os.PathLike) -> tuple[np.ndarray, list[str], float]:
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    lines = path.read_text().splitlines()
    try:
        meta = dict(zip(lines[1].split("\t"), lines[2].split("\t")))
        fps = float(meta["DataRate"])
        names = [n for n in lines[3].split("\t")[2:] if n]
        rows = [line.split("\t") for line in lines[5:] if line.strip()]
        data = np.array([[float(v) if v else np.nan for v in r[2:2 + 3 * len(names)]] for r in rows])
    except (IndexError, KeyError, ValueError) as exc:
        raise InputError(f"{path}: not a TRC file ({exc})") from None
    return lab_to_camera(data.reshape(len(rows), len(names), 3) / 1000.0), names, fps


def write_csv_wide(path: str | os.PathLike, trajectories: np.ndarray, names: list[str], fps: float) -> None:
    """One row per frame: ``time_s`` then ``<marker>_x_m, _y_m, _z_m`` (camera frame, metres; empty = missing)."""
    x = _check(trajectories, names)
    with atomic_file(path, newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["frame", "time_s"] + [f"{n}_{a}_m" for n in names for a in "xyz"])
        for t in range(len(x)):
            w.writerow([t, f"{t / fps:.6f}"] + ["" if not np.isfinite(v) else f"{v:.6f}" for v in x[t].ravel()])


def read_csv_wide(path: str | os.PathLike) -> tuple[np.ndarray, list[str], float]:
    path = Path(path)
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        header = next(r)
        rows = list(r)
    names = [h[:-4] for h in header[2::3]]
    data = np.array([[float(v) if v else np.nan for v in row[2:]] for row in rows]).reshape(len(rows), len(names), 3)
    times = np.array([float(row[1]) for row in rows])
    fps = 1.0 / float(np.median(np.diff(times))) if len(times) > 1 else 0.0
    return data, names, fps
