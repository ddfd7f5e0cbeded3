"""``overlay.mp4``: every processed colour frame with its results drawn (marker blobs, search windows, lost
markers, the selected flows, each link's twist direction and rate), from a finished run's files and its
recording. H.264 through imageio-ffmpeg when installed (``twistcap[video]``), else MPEG-4 through OpenCV, else a
PNG sequence (``overlay/NNNNNN.png``)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import cv2
import numpy as np

from ..errors import InputError
from ..io.results import read_markers_csv, read_twist_csv
from ..types import MarkerObservation
from .draw import draw_frame


def write_overlay(results: str | Path, *, recording=None, out: str | Path | None = None, encoder: str = "auto",
                  progress: Callable[[int, int], None] | None = None) -> Path:
    """Write the overlay video of the run in ``results`` (default ``results/overlay.mp4``) and return its path.

    ``recording`` is reopened from session.json's path when not given; ``encoder`` is ``auto``, ``ffmpeg``,
    ``opencv`` or ``png``.
    """
    from ..io.open import open_recording

    results = Path(results)
    session_file = results / "session.json"
    if not session_file.exists() or not (results / "markers.csv").exists():
        raise InputError(f"{results}: holds no finished run (no session.json and markers.csv)")
    try:
        session = json.loads(session_file.read_text(encoding="utf-8"))
        rec_path = session["recording"]["path"]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise InputError(f"{session_file}: not a twistcap session.json") from None
    if recording is None:
        if "live" in session:
            raise InputError(f"{results}: a live session has no recording to draw on (record it with --record)")
        from .._configload import from_dict
        from ..config import StereoConfig

        stereo = session.get("config", {}).get("stereo")
        recording = open_recording(rec_path, stereo=from_dict(StereoConfig, stereo, "session.json: config.stereo")
                                   if stereo else None)
    frames, _, names, data = read_markers_csv(results / "markers.csv")
    twist = read_twist_csv(results / "twist.csv") if (results / "twist.csv").exists() else {}
    flows = windows = None
    if (results / "flows.npz").exists():
        from ..io.flows import read_flows

        flows = read_flows(results / "flows.npz")
        windows = dict(zip(flows["window_frame"].tolist(), flows["windows"]))
    position_of = {int(n): k for k, n in enumerate(recording.frame_numbers)}
    # Each link's row in twist.csv and in flows.npz by frame number, looked up once per frame.
    twist_rows = {link: {int(f): i for i, f in enumerate(d["frame"])} for link, d in twist.items()}
    flow_rows = {link: {int(f): k for k, f in enumerate(flows[f"{link}.frame"])}
                 for link in twist if flows is not None and f"{link}.frame" in flows}
    out = Path(out) if out is not None else results / "overlay.mp4"
    sink = _open_sink(out, recording.camera.width, recording.camera.height, recording.fps, encoder)
    try:
        for t, number in enumerate(frames):
            if int(number) not in position_of:
                raise InputError(f"{rec_path}: has no frame {number}, which markers.csv lists (another recording?)")
            frame = recording.read(position_of[int(number)])
            win = windows.get(int(number)) if windows is not None else None
            markers = [MarkerObservation(name, data["positions"][t, k], data["pixels"][t, k], int(data["n_px"][t, k]),
                                         "tracked" if data["tracked"][t, k] else "lost",
                                         window=tuple(int(x) for x in win[k]) if win is not None and win[k, 0] >= 0
                                         else None)
                       for k, name in enumerate(names)]
            estimates = [_estimate(link, d, twist_rows[link][int(number)], flows, flow_rows.get(link, {}).get(int(number)))
                         for link, d in twist.items() if int(number) in twist_rows[link]]
            sink.write(draw_frame(frame.color, markers, estimates, recording.camera))
            if progress:
                progress(t + 1, len(frames))
        sink.close()
    except BaseException:
        sink.abort()
        raise
    return sink.path


def _estimate(link: str, d: dict, i: int, flows, k: int | None) -> SimpleNamespace:
    """What draw_frame needs of link ``link`` at row ``i`` of its twist.csv rows and row ``k`` of its flows."""
    flow = kept = None
    if k is not None:
        a, b = flows[f"{link}.offsets"][k], flows[f"{link}.offsets"][k + 1]
        start = flows[f"{link}.start"][a:b].astype(np.float64)
        flow = SimpleNamespace(start=start, end=start + flows[f"{link}.delta"][a:b].astype(np.float64),
                               valid=np.ones(b - a, bool))
        kept = flows[f"{link}.kept"][a:b]
    return SimpleNamespace(link=link, rate_deg=float(d["rate"][i]), twist_deg=float(d["twist"][i]), flow=flow,
                           kept=kept)


class _Sink:
    """Frames to a video file or a PNG folder under a temporary name, renamed into place on close."""

    def __init__(self, path: Path, tmp: Path, write, close) -> None:
        self.path, self.tmp, self._write, self._close = path, tmp, write, close

    def write(self, rgb: np.ndarray) -> None:
        self._write(rgb)

    def close(self) -> None:
        self._close()
        if self.path.exists():
            shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self._close()
        except Exception:
            pass
        if self.tmp.is_dir():
            shutil.rmtree(self.tmp, ignore_errors=True)
        else:
            self.tmp.unlink(missing_ok=True)


def _open_sink(out: Path, width: int, height: int, fps: float, encoder: str) -> _Sink:
    if encoder not in ("auto", "ffmpeg", "opencv", "png"):
        raise InputError(f"encoder: expected auto, ffmpeg, opencv or png, got {encoder!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    if encoder in ("auto", "ffmpeg"):
        try:
            import imageio_ffmpeg
        except ImportError:
            if encoder == "ffmpeg":
                raise InputError("encoder ffmpeg: pip install 'twistcap[video]' (imageio-ffmpeg)") from None
        else:
            tmp = out.with_name(out.stem + ".part" + out.suffix)
            gen = imageio_ffmpeg.write_frames(str(tmp), (width, height), fps=fps, codec="libx264",
                                              pix_fmt_out="yuv420p", macro_block_size=2, quality=7,
                                              ffmpeg_log_level="error")
            gen.send(None)
            return _Sink(out, tmp, lambda rgb: gen.send(np.ascontiguousarray(rgb)), gen.close)
    if encoder in ("auto", "opencv"):
        tmp = out.with_name(out.stem + ".part" + out.suffix)
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        if writer.isOpened():
            return _Sink(out, tmp, lambda rgb: writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)), writer.release)
        if encoder == "opencv":
            raise InputError("encoder opencv: this OpenCV cannot write MPEG-4")
    folder = out.with_suffix("") if out.suffix else out
    tmp = folder.with_name(folder.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    count = [0]

    def write(rgb):
        cv2.imwrite(str(tmp / f"{count[0]:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        count[0] += 1

    return _Sink(folder, tmp, write, lambda: None)
