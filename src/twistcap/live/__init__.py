"""Live capture: a camera (RealSense, OpenCV stereo) or a replayed recording through the per-frame pipeline
in real time, dropping frames rather than queueing them when processing falls behind.

>>> # source = open_source("replay:rec/")
>>> # result = capture(source, load_config("rec/markers.toml"), "live_out", duration_s=10)
"""

from .capture import LiveResult, capture
from .slot import Captured, LatestSlot
from .sources import OpenCVSource, RealSenseSource, ReplaySource, Source, open_source

__all__ = ["Captured", "LatestSlot", "LiveResult", "OpenCVSource", "RealSenseSource", "ReplaySource", "Source",
           "capture", "open_source"]
