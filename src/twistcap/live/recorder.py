"""Writes what a live source captured as a recording that ``twistcap run`` reads again, in a background
thread that never stalls capture: frames wait in a bounded queue (two seconds' worth); when the disk cannot
keep up, frames beyond it are left out of the recording and counted."""

from __future__ import annotations

import json
import queue
import threading
from pathlib import Path

import cv2
import numpy as np

from ..calib.camera import points_to_depth
from ..io.atomic import atomic_directory
from .slot import Captured

_DONE = object()


class BackgroundRecorder:
    """RGB-D sources: the twistcap layout (colour and 16-bit depth PNGs, camera.json); stereo sources: the
    stereo layout (the raw left and right views, stereo.yaml, camera.json with the fps)."""

    def __init__(self, path: str | Path, source, *, stereo_yaml: str | Path | None = None) -> None:
        self.path = Path(path)
        self.source = source
        self.stereo = source.stereo_q is not None
        if self.stereo and stereo_yaml is None:
            from ..errors import InputError

            raise InputError(f"{path}: recording a stereo replay is not supported (the recording exists already)")
        self.stereo_yaml = stereo_yaml
        self.written = 0
        self.skipped = 0  # frames the writer could not take in time
        self.error: Exception | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=max(4, int(2 * source.fps)))
        self._ctx = atomic_directory(self.path)
        self._root = self._ctx.__enter__()
        self._prepare()
        self._thread = threading.Thread(target=self._write_all, name="twistcap-recorder", daemon=True)
        self._thread.start()

    def _prepare(self) -> None:
        from ..io.recording import camera_to_dict

        if self.stereo:
            (self._root / "left").mkdir()
            (self._root / "right").mkdir()
            (self._root / "stereo.yaml").write_bytes(Path(self.stereo_yaml).read_bytes())
            (self._root / "camera.json").write_text(json.dumps({"fps": self.source.fps}) + "\n")
        else:
            (self._root / "color").mkdir()
            (self._root / "depth").mkdir()
            data = {**camera_to_dict(self.source.camera), "fps": self.source.fps}
            (self._root / "camera.json").write_text(json.dumps(data, indent=2) + "\n")

    def add(self, item: Captured) -> None:
        """Called by the source's thread for every captured frame; never blocks."""
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.skipped += 1

    def _write_all(self) -> None:
        fast = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # speed over size: the writer shares the cores with capture
        while True:
            item = self._queue.get()
            if item is _DONE:
                return
            if self.error is not None:
                continue
            try:
                n = f"{item.index:06d}.png"
                if self.stereo:
                    left, right = item.raw
                    for side, image in (("left", left), ("right", right)):
                        _write(self._root / side / n, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), fast)
                else:
                    _write(self._root / "color" / n, cv2.cvtColor(np.asarray(item.frame.color), cv2.COLOR_RGB2BGR),
                           fast)
                    _write(self._root / "depth" / n, points_to_depth(item.frame.points, self.source.camera), fast)
                self.written += 1
            except Exception as exc:  # reported when the recording is closed
                self.error = exc

    def close(self, keep: bool = True) -> Path | None:
        """Write what is queued, then rename the folder into place (``keep``) or remove it."""
        self._queue.put(_DONE)
        self._thread.join()
        if keep and self.written and self.error is None:
            self._ctx.__exit__(None, None, None)
            return self.path
        self._ctx.__exit__(RuntimeError, RuntimeError("recording abandoned"), None)
        return None


def _write(path: Path, image: np.ndarray, params: list) -> None:
    if not cv2.imwrite(str(path), image, params):
        raise OSError(f"{path}: could not write the image")
