"""``twistcap info``: facts about a recording, decoding a sample of its frames."""

from __future__ import annotations

from typing import Any

import numpy as np

from .recording import Recording


def summarize_recording(recording: Recording, *, max_frames: int = 30) -> dict[str, Any]:
    """Static facts plus depth range and invalid-depth fraction over up to ``max_frames`` frames
    spread evenly through the recording (0 = every frame)."""
    info = recording.describe()
    n = len(recording)
    positions = np.arange(n) if max_frames <= 0 or n <= max_frames else \
        np.unique(np.linspace(0, n - 1, max_frames).round().astype(int))
    lo, hi, invalid, pixels = np.inf, -np.inf, 0, 0
    for p in positions:
        z = recording.read(int(p)).depth
        valid = np.isfinite(z)
        invalid += int(z.size - valid.sum())
        pixels += z.size
        if valid.any():
            lo = min(lo, float(z[valid].min()))
            hi = max(hi, float(z[valid].max()))
    info["frames_sampled"] = len(positions)
    info["depth_min_m"] = lo if np.isfinite(lo) else None
    info["depth_max_m"] = hi if np.isfinite(hi) else None
    info["invalid_depth_fraction"] = invalid / max(pixels, 1)
    return info


def format_summary(info: dict[str, Any]) -> str:
    d0, d1 = info.get("depth_min_m"), info.get("depth_max_m")
    depth = f"{d0:.3f} .. {d1:.3f} m" if d0 is not None else "no valid depth"
    rows = [
        ("recording", info["path"]),
        ("layout", info["layout"]),
        ("frames", str(info["frames"])),
        ("size", f"{info['width']} x {info['height']}"),
        ("fps", f"{info['fps']:.3f}"),
        ("first timestamp", f"{info['first_timestamp']:.6f} s"),
        ("last timestamp", f"{info['last_timestamp']:.6f} s"),
        ("depth range", depth),
        ("invalid depth", f"{100 * info['invalid_depth_fraction']:.2f} %"),
        ("frames sampled", str(info["frames_sampled"])),
    ]
    for key in ("camera", "unmatched_colour_frames", "groundtruth_poses", "baseline_m"):
        if key in info:
            rows.append((key.replace("_", " "), str(info[key])))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
