"""twistcap: low-cost motion capture from one RGB-D or stereo camera, with forearm twist from 3D flow.

The Python API in four calls::

    recording = twistcap.open_recording("my_recording")       # a folder: twistcap, TUM or stereo layout
    config = twistcap.load_config("markers.toml")              # markers, links, stage settings
    for result in twistcap.process(recording, config): ...     # one FrameResult per frame, as it is decoded
    result = twistcap.run(recording, config, out="results")    # a RunResult; outputs written when out is given

Around them: ``capture(open_source("realsense"), config, out)`` for live capture, ``run_batch(paths, config,
out)`` for many recordings on Dask, ``write_report(out)`` and ``write_overlay(out)`` to look at a run.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("twistcap")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

from .errors import InputError, ShapeError, TwistcapError  # noqa: E402
from .types import CameraModel, Flow3D, Frame, MarkerObservation  # noqa: E402

# The rest is imported on first use, so that `import twistcap` (and the command line's --help) stays quick.
_LAZY = {"load_config": ("config", "load_session_config"), "open_recording": ("io.open", "open_recording"),
         "Recording": ("io.recording", "Recording"), "Pipeline": ("pipeline", "Pipeline"),
         "process": ("pipeline", "process"), "run": ("pipeline", "run"), "track": ("pipeline", "track"),
         "FrameResult": ("results", "FrameResult"), "LinkTwistSeries": ("results", "LinkTwistSeries"),
         "RunResult": ("results", "RunResult"), "render_example": ("demo", "render_example"),
         "open_source": ("live", "open_source"), "capture": ("live", "capture"), "run_batch": ("batch", "run_batch"),
         "write_report": ("report", "write_report"), "write_overlay": ("report", "write_overlay")}


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(import_module(f".{module}", __name__), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'twistcap' has no attribute {name!r}")


__all__ = ["CameraModel", "Flow3D", "Frame", "FrameResult", "InputError", "LinkTwistSeries", "MarkerObservation",
           "Pipeline", "Recording", "RunResult", "ShapeError", "TwistcapError", "__version__", "capture", "load_config",
           "open_recording", "open_source", "process", "render_example", "run", "run_batch", "track", "write_overlay",
           "write_report"]
