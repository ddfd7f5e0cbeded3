"""Render a synthetic recording with its ground truth."""

from __future__ import annotations

import json
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np

from .._configload import to_dict, to_toml
from ..calib.camera import project, ray_map
from ..errors import InputError
from ..io.twistcap_layout import RecordingWriter
from ..types import CameraModel
from .motion import SceneMotion, crossing_motion, motion_from_c3d, motion_from_csv, parametric_motion
from .render import render
from .scene import SceneModel
from ..calib.camera import metres_to_units
from .sensor import NoiseBank, lighting_gain, noisy_color, noisy_depth
from .truth import TruthWriter


def synth_camera(config) -> CameraModel:
    """The virtual camera: square pixels, principal point at the image centre."""
    return CameraModel(config.width, config.height, config.focal_px, config.focal_px, (config.width - 1) / 2.0,
                       (config.height - 1) / 2.0, (), config.sensor.depth_scale)


def build_motion(config) -> SceneMotion:
    """The SceneMotion a SynthConfig asks for."""
    if config.motion == "parametric":
        return parametric_motion(config.parametric, config.frames, config.fps)
    if config.motion == "crossing":
        return crossing_motion(config.parametric, config.frames, config.fps)
    if config.motion == "csv":
        motion = motion_from_csv(config.motion_file, config.fps)
    else:
        motion = motion_from_c3d(config.motion_file, config.fps, start_s=config.c3d_start_s,
                                 duration_s=(config.frames - 1) / config.fps, up=config.c3d_up,
                                 distance_m=config.c3d_distance_m or None, in_place=config.c3d_in_place,
                                 azimuth_deg=config.c3d_azimuth_deg)
    return _truncate(motion, config.frames)


def _truncate(motion: SceneMotion, n: int) -> SceneMotion:
    if motion.n_frames <= n:
        return motion
    from dataclasses import replace

    arms = tuple(replace(a, shoulder=a.shoulder[:n], elbow=a.elbow[:n], wrist=a.wrist[:n],
                         forearm_reference=a.forearm_reference[:n],
                         twist_profile=None if a.twist_profile is None else (a.twist_profile[0],
                                                                             a.twist_profile[1][:n]))
                 for a in motion.arms)
    return SceneMotion(motion.fps, arms, motion.torso_origin[:n], motion.torso_rotation[:n])


def tracking_config(scene: SceneModel, camera: CameraModel, config) -> dict:
    """A markers.toml for the scene: HSV ranges around each marker colour, the arm links."""
    markers = []
    shared = config.marker_palette == "shared" or len({m.hsv for m in scene.markers}) < len(scene.markers)
    for m in scene.markers:
        h, s, v = m.hsv
        entry = {"name": m.name, "hsv_low": [int((h - 10) % 180), max(0, s - 95), 60],
                 "hsv_high": [int((h + 10) % 180), 255, 255]}
        if shared:
            uv = project(m.centres[0], camera)
            entry["initial_px"] = [round(float(uv[0]), 1), round(float(uv[1]), 1)]
        markers.append(entry)
    links = []
    for side in sorted({m.side for m in scene.markers}):
        links.append({"name": f"{side}_UPPERARM", "from": f"{side}_SHOULDER", "to": f"{side}_ELBOW", "twist": False})
        links.append({"name": f"{side}_FOREARM", "from": f"{side}_ELBOW", "to": f"{side}_WRIST", "twist": True})
    return {"marker_radius_m": config.marker_radius_m, "marker": markers, "link": links}


def synthesize(out: str | Path, config, *, overwrite: bool = False,
               progress: Callable[[int, int], None] | None = None) -> dict:
    """Render ``config`` into the recording folder ``out`` (written atomically).

    Returns a summary dict (frames, seconds, frames per second of rendering).
    """
    from .. import __version__

    camera = synth_camera(config)
    motion = build_motion(config)
    scene = SceneModel(config, motion, camera)
    rays = ray_map(camera)
    rng = np.random.default_rng(config.seed + 1)
    bank = NoiseBank(rng, (camera.height, camera.width))
    background = scene.background() if scene.static_lighting else None  # a moving light shades the wall anew
    T = motion.n_frames
    started = time.perf_counter()
    render_s = 0.0
    if config.stereo:
        from .stereo import StereoRecordingWriter

        writer_ctx = StereoRecordingWriter(out, camera, motion.fps, overwrite=overwrite, config=config)
    else:
        writer_ctx = RecordingWriter(out, camera, motion.fps, overwrite=overwrite)
    # PNG encoding (OpenCV, without the GIL) runs on a thread of its own while the next frame renders.
    with writer_ctx as writer, ThreadPoolExecutor(1, thread_name_prefix="twistcap-synth-write") as encoder:
        truth = TruthWriter(writer.root / "truth", scene, images=config.write_truth_images)
        pending: deque = deque()
        for t in range(T):
            t0 = time.perf_counter()
            prims, owners = scene.primitives(t)
            result = render(prims, camera, rays, background, scene.lighting(t))
            gain = lighting_gain(t, T, motion.fps, config.sensor)
            color = noisy_color(result.color, gain, config.sensor, rng, bank)
            render_s += time.perf_counter() - t0
            if config.stereo:
                writer.add_stereo(t, color, scene, rays, gain, rng)  # draws from rng: stays in this thread
            else:
                depth = metres_to_units(noisy_depth(result.depth, config.sensor, rng, bank), camera.depth_scale)
                pending.append(encoder.submit(writer.add, t, color, depth))
            pending.append(encoder.submit(truth.add, t, result, prims, owners))
            while len(pending) > 2:  # at most a frame ahead: memory stays flat
                pending.popleft().result()
            if progress:
                progress(t + 1, T)
        for job in pending:
            job.result()
        truth.finish()
        (writer.root / "markers.toml").write_text(
            "# Tracking configuration for this synthetic scene (written by twistcap synth)\n"
            + to_toml(tracking_config(scene, camera, config)))
        (writer.root / "truth" / "synth.json").write_text(json.dumps(
            {"twistcap_version": __version__, "config": to_dict(config)}, indent=2) + "\n")
    elapsed = time.perf_counter() - started
    return {"path": str(out), "frames": T, "seconds": elapsed, "render_fps": T / max(render_s, 1e-9),
            "total_fps": T / max(elapsed, 1e-9)}

