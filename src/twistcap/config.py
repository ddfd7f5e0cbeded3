"""Configuration: TOML files loaded into frozen dataclasses, one per stage. Unknown keys are errors.

The marker/run configuration (``markers.toml``) looks like::

    marker_radius_m = 0.02
    [tracker]                 # optional, see TrackerConfig
    [[marker]]
    name = "R_WRIST"
    hsv_low = [17, 130, 60]
    hsv_high = [37, 255, 255]
    [[link]]
    name = "R_FOREARM"
    from = "R_ELBOW"
    to = "R_WRIST"
    twist = true
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ._configload import from_dict, to_dict, to_toml
from .errors import InputError

# --- synthetic scenes ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ParametricMotion:
    """Sinusoidal arm motion (degrees, hertz, metres). Both arms; the left arm is phase-shifted."""

    distance_m: float = 1.45
    shoulder_height_m: float = -0.12
    shoulder_half_width_m: float = 0.19
    upper_arm_length_m: float = 0.29
    forearm_length_m: float = 0.26
    shoulder_flexion_deg: float = 20.0
    abduction_deg: float = 35.0
    internal_rotation_deg: float = -70.0
    shoulder_swing_deg: float = 12.0
    shoulder_hz: float = 0.25
    elbow_flexion_deg: float = 100.0
    elbow_amplitude_deg: float = 20.0
    elbow_hz: float = 0.4
    twist_amplitude_deg: float = 70.0
    twist_hz: float = 0.5
    twist_phase_deg: float = 0.0
    left_phase_deg: float = 100.0
    sway_m: float = 0.02
    sway_hz: float = 0.15


@dataclass(frozen=True)
class SensorConfig:
    """Simulated sensor effects. Set a value to 0 to switch the effect off."""

    depth_noise_k: float = 0.0015  # sigma_z = k * z^2 (metres)
    edge_jump_m: float = 0.04  # depth jump to a 4-neighbour that invalidates a pixel
    edge_mode: Literal["invalid", "mixed"] = "invalid"  # "mixed": flying pixels between the two depths
    hole_fraction: float = 0.004  # fraction of pixels in random invalid blobs
    color_noise: float = 2.0  # standard deviation, 8-bit levels
    gain_amplitude: float = 0.3  # lighting gain 1 + a * sin(2 pi t / period)
    gain_period_s: float = 0.0  # 0 = the sequence duration
    depth_scale: float = 5000.0  # stored depth units per metre


@dataclass(frozen=True)
class HideSpan:
    """Do not render ``marker`` in frames ``start`` .. ``stop - 1``."""

    marker: str
    start: int
    stop: int


@dataclass(frozen=True)
class MarkerColor:
    """Colour of one synthetic marker as OpenCV HSV (H 0..179, S and V 0..255)."""

    name: str
    hsv: tuple[int, int, int]


@dataclass(frozen=True)
class SynthConfig:
    """Everything that defines a synthetic recording (``twistcap synth --config synth.toml``)."""

    frames: int = 90
    fps: float = 30.0
    width: int = 640
    height: int = 480
    focal_px: float = 525.0
    seed: int = 0
    motion: Literal["parametric", "csv", "c3d"] = "parametric"
    motion_file: str = ""
    c3d_start_s: float = 0.0
    c3d_up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = "+z"
    c3d_distance_m: float = 0.0  # 0 = fit the arms into the image
    c3d_in_place: bool = True
    parametric: ParametricMotion = field(default_factory=ParametricMotion)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    marker_radius_m: float = 0.02
    marker_palette: Literal["distinct", "shared"] = "distinct"
    marker_colors: tuple[MarkerColor, ...] = ()
    sleeve: Literal["textured", "plain"] = "textured"
    sleeve_relief_m: float = 0.0015
    hide: tuple[HideSpan, ...] = ()
    stereo: bool = False
    baseline_m: float = 0.12
    write_truth_images: bool = True

    def __post_init__(self) -> None:
        _positive(self, "frames", "fps", "width", "height", "focal_px", "marker_radius_m", "baseline_m")
        if self.motion in ("csv", "c3d") and not self.motion_file:
            raise InputError(f"motion = {self.motion!r} needs motion_file")


def _positive(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise InputError(f"{name}: must be positive, got {value!r}")


def load_toml(path: str | Path) -> dict:
    """Read a TOML file; a missing or malformed file is an :class:`InputError` naming it."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise InputError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: malformed TOML ({exc})") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read config ({exc.strerror})") from None


def load_synth_config(path: str | Path | None = None, **overrides) -> SynthConfig:
    """SynthConfig from a TOML file (or defaults), then keyword overrides (dotted names allowed)."""
    data = load_toml(path) if path else {}
    for key, value in overrides.items():
        if value is None:
            continue
        target = data
        parts = key.split(".")
        for part in parts[:-1]:
            target = target.setdefault(part, {})
        target[parts[-1]] = value
    return from_dict(SynthConfig, data, f"{path or 'synth config'}:")


__all__ = ["HideSpan", "MarkerColor", "ParametricMotion", "SensorConfig", "SynthConfig", "load_synth_config",
           "load_toml", "to_dict", "to_toml"]
