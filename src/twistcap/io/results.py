"""Result files of a session: markers.csv, twist.csv, session.json (formats in docs/formats.md)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import InputError
from ..types import MarkerObservation

MARKER_COLUMNS = ["frame", "time_s", "marker", "x_m", "y_m", "z_m", "u_px", "v_px", "n_px", "state"]
TWIST_COLUMNS = ["frame", "time_s", "link", "direction", "twist_rate_deg_per_frame", "twist_deg", "n_flows",
                 "confidence"]
#: The twist profile along the link (docs/conventions.md); files written before it have the columns above only.
PROFILE_COLUMNS = ["proximal_twist_deg", "twist_slope_deg_per_m"]


def _num(value: float, digits: int) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


class MarkerCsvWriter:
    """Streams markers.csv rows (one per frame and marker); coordinates empty when lost."""

    def __init__(self, handle: IO[str]) -> None:
        self.writer = csv.writer(handle, lineterminator="\n")
        self.writer.writerow(MARKER_COLUMNS)

    def write(self, frame: int, time_s: float, observations: list[MarkerObservation]) -> None:
        for o in observations:
            x, y, z = (float(v) for v in o.position)
            u, v = (float(c) for c in o.pixel)
            tracked = o.state == "tracked"
            self.writer.writerow([frame, f"{time_s:.6f}", o.name, _num(x, 6) if tracked else "",
                                  _num(y, 6) if tracked else "", _num(z, 6) if tracked else "",
                                  _num(u, 2) if tracked else "", _num(v, 2) if tracked else "",
                                  o.n_px if tracked else 0, o.state])


class TwistCsvWriter:
    """Streams twist.csv rows (one per frame and twist link)."""

    def __init__(self, handle: IO[str]) -> None:
        self.writer = csv.writer(handle, lineterminator="\n")
        self.writer.writerow(TWIST_COLUMNS + PROFILE_COLUMNS)

    def write(self, frame: int, time_s: float, estimate) -> None:
        e = estimate
        slope = (e.twist_deg - e.proximal_twist_deg) / e.link_length_m if e.link_length_m > 0 else float("nan")
        self.writer.writerow([frame, f"{time_s:.6f}", e.link, int(e.direction), _num(e.rate_deg, 4),
                              _num(e.twist_deg, 4), int(e.n_flows), _num(e.confidence, 3),
                              _num(e.proximal_twist_deg, 4), _num(slope, 4)])


PALM_COLUMNS = ["frame", "time_s", "link", "qw", "qx", "qy", "qz", "x_m", "y_m", "z_m"]


class PalmCsvWriter:
    """Hand orientation per frame and twist link: unit quaternion (camera frame; the hand frame's x runs along
    the link) and its origin at the link's ``to`` marker. Empty when unknown."""

    def __init__(self, handle: IO[str]) -> None:
        self.writer = csv.writer(handle, lineterminator="\n")
        self.writer.writerow(PALM_COLUMNS)

    def write(self, frame: int, time_s: float, link: str, rotation: np.ndarray, origin: np.ndarray) -> None:
        if np.isfinite(rotation).all():
            from ..geometry import rotation_to_quaternion

            q = [f"{v:.6f}" for v in rotation_to_quaternion(rotation)]
        else:
            q = ["", "", "", ""]
        o = [_num(float(v), 6) for v in origin]
        self.writer.writerow([frame, f"{time_s:.6f}", link, *q, *o])


def session_links(session: dict, where: str) -> list:
    """The LinkSpecs of a session.json's configuration (``where`` names the file in errors)."""
    from .._configload import from_dict
    from ..config import LinkSpec

    entries = session.get("config", {}).get("link", []) if isinstance(session, dict) else []
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{where}: no links in the session's configuration")
    return [from_dict(LinkSpec, e, f"{where}: link {k}") for k, e in enumerate(entries)]

def _reader(what: str):
    """Any failure to read or parse the file becomes one :class:`InputError` naming it (the reader's own
    messages, which say more, pass through)."""
    import functools

    def wrap(read):
        @functools.wraps(read)
        def guarded(path, *args, **kwargs):
            try:
                return read(path, *args, **kwargs)
            except InputError:
                raise
            except FileNotFoundError:
                raise InputError(f"{path}: file not found") from None
            except UnicodeDecodeError:
                raise InputError(f"{path}: not a {what} (not UTF-8 text)") from None
            except (ValueError, KeyError, IndexError, TypeError, csv.Error, OSError) as exc:
                raise InputError(f"{path}: malformed {what} ({type(exc).__name__})") from None
        return guarded
    return wrap


def _complete_rows(reader: csv.DictReader, path: Path):
    """The rows of ``reader`` with their line numbers; a row with fields missing or extra (a truncated or
    damaged file) is an error naming its line."""
    for r in reader:
        if None in r or None in r.values():
            raise InputError(f"{path}:{reader.line_num}: row has {'too many' if None in r else 'missing'} fields "
                             f"(truncated or damaged file?)")
        yield reader.line_num, r


@_reader("palm.csv")
def read_palm_csv(path: str | Path, frames: int) -> dict[str, np.ndarray]:
    """palm.csv -> {link: (frames, 3, 3) hand frames, camera frame; NaN where unknown or absent}."""
    from scipy.spatial.transform import Rotation

    path = Path(path)
    out: dict[str, np.ndarray] = {}
    try:
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            if reader.fieldnames is None or [f for f in PALM_COLUMNS if f not in reader.fieldnames]:
                raise InputError(f"{path}: not a palm.csv (expected columns {', '.join(PALM_COLUMNS)})")
            for _, r in _complete_rows(reader, path):
                frame = int(r["frame"])
                R = out.setdefault(r["link"], np.full((frames, 3, 3), np.nan))
                if r["qw"] and 0 <= frame < frames:
                    w, x, y, z = (float(r[k]) for k in ("qw", "qx", "qy", "qz"))
                    R[frame] = Rotation.from_quat([x, y, z, w]).as_matrix()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except ValueError:
        raise InputError(f"{path}: malformed palm.csv") from None
    return out


@_reader("twist.csv")
def read_twist_csv(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """twist.csv -> {link: {"frame", "time_s", "direction", "rate", "twist", "n_flows", "confidence",
    "proximal_twist", "slope"}} (NaN where empty, or where an older file has no profile columns)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    out: dict[str, dict[str, list]] = {}
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        if reader.fieldnames is None or [c for c in TWIST_COLUMNS if c not in reader.fieldnames]:
            raise InputError(f"{path}: not a twist.csv (expected columns {', '.join(TWIST_COLUMNS)})")
        for _, r in _complete_rows(reader, path):
            d = out.setdefault(r["link"], {k: [] for k in ("frame", "time_s", "direction", "rate", "twist", "n_flows",
                                                            "confidence", "proximal_twist", "slope")})
            d["frame"].append(int(r["frame"]))
            d["time_s"].append(float(r["time_s"]))
            d["direction"].append(int(r["direction"]))
            d["rate"].append(float(r["twist_rate_deg_per_frame"]) if r["twist_rate_deg_per_frame"] else np.nan)
            d["twist"].append(float(r["twist_deg"]) if r["twist_deg"] else np.nan)
            d["n_flows"].append(int(r["n_flows"]))
            d["confidence"].append(float(r["confidence"]) if r["confidence"] else np.nan)
            d["proximal_twist"].append(float(r["proximal_twist_deg"]) if r.get("proximal_twist_deg") else np.nan)
            d["slope"].append(float(r["twist_slope_deg_per_m"]) if r.get("twist_slope_deg_per_m") else np.nan)
    return {k: {kk: np.asarray(vv) for kk, vv in v.items()} for k, v in out.items()}


@_reader("markers.csv")
def read_markers_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str], dict[str, np.ndarray]]:
    """Read markers.csv into arrays.

    Returns
    -------
    frames : (T,) int
    times : (T,) float seconds
    names : list of N marker names (first-appearance order)
    data : dict with ``positions`` (T, N, 3) metres (NaN when lost), ``pixels`` (T, N, 2), ``n_px`` (T, N),
        ``tracked`` (T, N) bool
    """
    path = Path(path)
    try:
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            if reader.fieldnames is None or [f for f in MARKER_COLUMNS if f not in reader.fieldnames]:
                raise InputError(f"{path}: not a markers.csv (expected columns {', '.join(MARKER_COLUMNS)})")
            rows = list(_complete_rows(reader, path))
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    names: list[str] = []
    frames: list[int] = []
    for _, r in rows:
        if r["marker"] not in names:
            names.append(r["marker"])
        f = int(r["frame"])
        if not frames or frames[-1] != f:
            frames.append(f)
    index = {f: i for i, f in enumerate(frames)}
    col = {n: k for k, n in enumerate(names)}
    T, N = len(frames), len(names)
    pos = np.full((T, N, 3), np.nan)
    pix = np.full((T, N, 2), np.nan)
    npx = np.zeros((T, N), dtype=np.int64)
    tracked = np.zeros((T, N), dtype=bool)
    times = np.zeros(T)
    for lineno, r in rows:
        i, k = index[int(r["frame"])], col[r["marker"]]
        times[i] = float(r["time_s"])
        if r["state"] == "tracked":
            try:
                pos[i, k] = [float(r["x_m"]), float(r["y_m"]), float(r["z_m"])]
                pix[i, k] = [float(r["u_px"]), float(r["v_px"])]
            except ValueError:
                raise InputError(f"{path}:{lineno}: tracked row without coordinates") from None
            npx[i, k] = int(r["n_px"])
            tracked[i, k] = True
    return np.array(frames), times, names, {"positions": pos, "pixels": pix, "n_px": npx, "tracked": tracked}


def write_session(path: Path, data: dict[str, Any]) -> None:
    from .atomic import atomic_file

    with atomic_file(path) as handle:
        json.dump(data, handle, indent=2, default=_json_default)
        handle.write("\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")

