"""twistcap: low-cost motion capture from one RGB-D or stereo camera, with forearm twist from 3D flow."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("twistcap")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

from .errors import InputError, ShapeError, TwistcapError  # noqa: E402
from .types import CameraModel, Flow3D, Frame, MarkerObservation  # noqa: E402

__all__ = ["CameraModel", "Flow3D", "Frame", "InputError", "MarkerObservation", "ShapeError", "TwistcapError",
           "__version__"]
