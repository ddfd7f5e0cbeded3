"""Drawing a frame's results onto its colour image: marker blobs, search windows, hidden and lost markers, the
invisible markers' flows (kept and rejected) and each link's twist direction and rate. Shared by the live
preview and the overlay video."""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..calib.camera import project
from ..markers import located
from ..types import CameraModel

TRACKED = (60, 220, 60)  # RGB
LOST = (230, 50, 50)
HIDDEN = (240, 150, 40)
WINDOW = (250, 210, 40)
KEPT = (40, 200, 255)
REJECTED = (150, 150, 150)


def draw_frame(color: np.ndarray, markers, twist, camera: CameraModel, *, max_flows: int = 150,
               flow_gain: float = 4.0) -> np.ndarray:
    """An RGB copy of ``color`` with the frame's results drawn on it.

    ``markers`` are :class:`~twistcap.types.MarkerObservation` (their ``window`` is drawn where known), ``twist``
    :class:`~twistcap.types.TwistEstimate`. Flows are drawn ``flow_gain`` times their length so that a turn of
    a degree per frame shows.
    """
    image = np.ascontiguousarray(color).copy()
    scale = max(1, image.shape[0] // 480)
    for m in markers:
        if m.window is not None:
            u0, u1, v0, v1 = m.window
            cv2.rectangle(image, (int(u0), int(v0)), (int(u1) - 1, int(v1) - 1), WINDOW, 1)
        if located(m):
            u, v = (int(round(x)) for x in m.pixel)
            r = max(4, int(math.sqrt(max(m.n_px, 1) / math.pi)))
            colour, label = (TRACKED, m.name) if m.tracked else (HIDDEN, f"{m.name} hidden")
            cv2.circle(image, (u, v), r, colour, (2 if m.tracked else 1) * scale)
            cv2.putText(image, label, (u + r + 2, v - r), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * scale, colour, scale)
        elif m.window is not None:
            u0, u1, v0, v1 = m.window
            cv2.putText(image, f"{m.name} lost", (int(u0) + 2, int(v0) + 14), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4 * scale, LOST, scale)
    for k, e in enumerate(twist):
        flow = e.flow
        if flow is not None and len(flow.start):
            kept = e.kept if e.kept is not None and len(e.kept) == len(flow.start) else np.zeros(len(flow.start), bool)
            ok = np.isfinite(flow.start).all(axis=1) & np.isfinite(flow.end).all(axis=1) & flow.valid
            idx = np.flatnonzero(ok)
            if len(idx) > max_flows:
                idx = idx[np.linspace(0, len(idx) - 1, max_flows).astype(int)]
            if len(idx):
                a = project(flow.start[idx], camera)
                b = project(flow.start[idx] + flow_gain * (flow.end[idx] - flow.start[idx]), camera)
                for i, (p, q) in zip(idx, zip(a, b)):
                    cv2.arrowedLine(image, _pt(p), _pt(q), KEPT if kept[i] else REJECTED, 1, tipLength=0.3)
        rate = e.rate_deg
        turning = "turning +x_L" if rate > 0 else "turning -x_L" if rate < 0 else "still"
        text = f"{e.link}: {turning} {rate:+.1f} deg/frame, twist {e.twist_deg:+.0f} deg" if rate == rate else \
            f"{e.link}: no estimate"
        cv2.putText(image, text, (8, 18 + 18 * k * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (255, 255, 255),
                    2 * scale)
        cv2.putText(image, text, (8, 18 + 18 * k * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (20, 20, 20), scale)
    return image


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))
