"""One entry point for every recording layout: the layout is told by what the folder (or file) holds."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from ..errors import InputError
from .recording import Recording


def open_recording(path: str | os.PathLike, *, camera: str | None = None, strict: bool = False,
                   stereo: Any = None, max_dt_s: float = 0.02) -> Recording:
    """Open a recording folder, detecting its layout.

    Parameters
    ----------
    path
        A twistcap folder (``camera.json``, ``color/``, ``depth/``), a TUM RGB-D folder (``rgb.txt``,
        ``depth.txt``), a stereo folder (``left/``, ``right/``, ``stereo.yaml``) or a RealSense file that
        ``rs.recorder`` wrote (``.bag``, ``.db3``; needs ``pyrealsense2``).
    camera
        TUM only: intrinsics preset (``tum-fr1``, ``tum-fr2``, ``tum-fr3``) used when the folder has
        no ``camera.json``.
    strict
        Treat gaps in frame numbering as errors instead of warnings.
    stereo
        Stereo only: a :class:`twistcap.config.StereoConfig` with the disparity parameters.
    max_dt_s
        TUM only: largest colour/depth timestamp difference for a pair (seconds).
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: recording not found")
    if not path.is_dir():
        if path.suffix.lower() in (".bag", ".db3"):
            from .realsense import RealSenseRecording

            return RealSenseRecording(path)
        raise InputError(f"{path}: a recording is a folder (or a RealSense .bag / .db3 file), this is a file")
    if (path / "rgb.txt").exists() or (path / "depth.txt").exists():
        from .tum import TumRecording

        if not max_dt_s > 0:
            raise InputError(f"{path}: the colour/depth association window must be positive, got {max_dt_s * 1000:g} ms")
        return TumRecording(path, camera_preset=camera, max_dt_s=max_dt_s)
    if (path / "left").is_dir() or (path / "stereo.yaml").exists():
        from .stereo import StereoRecording

        return StereoRecording(path, config=stereo, strict=strict)
    if (path / "camera.json").exists() or (path / "color").is_dir():
        from .twistcap_layout import TwistcapRecording

        return TwistcapRecording(path, strict=strict)
    raise InputError(f"{path}: not a recording (expected camera.json + color/ + depth/, "
                     f"a TUM folder with rgb.txt + depth.txt, or left/ + right/ + stereo.yaml)")
