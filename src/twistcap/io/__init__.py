"""Readers and writers of recordings."""

from .images import read_color, read_depth, write_png
from .open import open_recording
from .recording import Recording
from .tum import TUM_PRESETS, TumRecording, associate
from .twistcap_layout import RecordingWriter, TwistcapRecording, write_recording

__all__ = ["Recording", "RecordingWriter", "TUM_PRESETS", "TumRecording", "TwistcapRecording", "associate",
           "open_recording", "read_color", "read_depth", "write_png", "write_recording"]
