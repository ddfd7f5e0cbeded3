"""The ``--preview`` window: each processed frame with its results drawn (OpenCV highgui). Off, with one
warning, when there is no display or the installed OpenCV has no GUI (``opencv-python-headless``)."""

from __future__ import annotations

import os
import sys
import warnings

WINDOW = "twistcap live (q or Esc: stop)"


class Preview:
    def __init__(self, cv2, camera) -> None:
        self.cv2 = cv2
        self.camera = camera

    @classmethod
    def open(cls, camera) -> "Preview | None":
        import cv2

        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            warnings.warn("--preview: no display; capturing without the preview window")
            return None
        try:
            cv2.namedWindow(WINDOW, cv2.WINDOW_AUTOSIZE)
        except cv2.error:
            warnings.warn("--preview: this OpenCV has no GUI (opencv-python-headless); install opencv-python for "
                          "the preview window")
            return None
        return cls(cv2, camera)

    def show(self, frame, result) -> bool:
        """Draw and show one frame; False once the user closed the window or pressed q / Esc."""
        from ..report.draw import draw_frame

        cv2 = self.cv2
        image = draw_frame(frame.color, result.markers, result.twist, self.camera)
        cv2.imshow(WINDOW, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        key = cv2.waitKey(1) & 0xFF
        visible = cv2.getWindowProperty(WINDOW, cv2.WND_PROP_VISIBLE) >= 1
        return visible and key not in (ord("q"), 27)

    def close(self) -> None:
        try:
            self.cv2.destroyWindow(WINDOW)
        except self.cv2.error:
            pass
