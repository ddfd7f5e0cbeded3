"""What defines a synthetic recording (``twistcap synth --config synth.toml``): the motion, the subject, the
lighting and the sensor. Every option is validated; a bad value is one error line naming it."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from .._configload import from_dict
from ..config import apply_overrides, check_positive, load_toml
from ..errors import InputError


@dataclass(frozen=True)
class ParametricMotion:
    """Sinusoidal arm motion (degrees, hertz, metres). Both arms; the left arm is phase-shifted."""

    distance_m: float = 1.45  # the subject's distance from the camera
    shoulder_height_m: float = -0.12  # camera frame: negative is above the optical axis
    shoulder_half_width_m: float = 0.19
    upper_arm_length_m: float = 0.29
    forearm_length_m: float = 0.26
    # the shoulder's mean pose, and its swing (amplitude, frequency)
    shoulder_flexion_deg: float = 20.0
    abduction_deg: float = 35.0
    internal_rotation_deg: float = -70.0
    shoulder_swing_deg: float = 12.0
    shoulder_hz: float = 0.25
    # the elbow's mean flexion and its swing
    elbow_flexion_deg: float = 100.0
    elbow_amplitude_deg: float = 20.0
    elbow_hz: float = 0.4
    # the forearm's twist about its own axis (pronation/supination)
    twist_amplitude_deg: float = 70.0
    twist_hz: float = 0.5
    twist_phase_deg: float = 0.0
    left_phase_deg: float = 100.0  # the left arm's phase against the right
    sway_m: float = 0.02  # the body's sideways sway
    sway_hz: float = 0.15


@dataclass(frozen=True)
class SensorConfig:
    """Simulated sensor effects. Set a value to 0 to switch the effect off."""

    depth_noise_k: float = 0.0015  # sigma_z = k * z^2 (metres; Kinect v1's figure, 2.2 mm at 1.2 m)
    depth_noise_correlation_px: float = 2.0  # the noise is correlated over a Gaussian of this sigma (pixels),
    #   sigma_z unchanged, as in sensors that match windows (structured light, active stereo), whose neighbouring
    #   pixels share their errors; 0: independent per pixel
    edge_jump_m: float = 0.04  # depth jump to a 4-neighbour that invalidates a pixel
    edge_mode: Literal["invalid", "mixed"] = "invalid"  # "mixed": flying pixels between the two depths
    hole_fraction: float = 0.004  # fraction of pixels in random invalid blobs
    color_noise: float = 2.0  # standard deviation, 8-bit levels
    gain_amplitude: float = 0.3  # global lighting gain 1 + a * sin(2 pi t / period) (exposure, flicker)
    gain_period_s: float = 0.0  # 0 = the sequence duration
    depth_scale: float = 5000.0  # stored depth units per metre

    def __post_init__(self) -> None:
        for name in ("depth_noise_k", "depth_noise_correlation_px", "edge_jump_m", "color_noise", "gain_amplitude",
                     "gain_period_s"):
            if not getattr(self, name) >= 0:
                raise InputError(f"sensor.{name}: must be zero or positive, got {getattr(self, name)!r}")
        if self.depth_noise_correlation_px > 10:
            raise InputError(f"sensor.depth_noise_correlation_px: at most 10 pixels, got "
                             f"{self.depth_noise_correlation_px!r}")
        if not 0 <= self.hole_fraction < 1:
            raise InputError(f"sensor.hole_fraction: must be from 0 to below 1, got {self.hole_fraction!r}")
        if self.gain_amplitude >= 1:
            raise InputError(f"sensor.gain_amplitude: must be below 1 (the gain would reach 0), got "
                             f"{self.gain_amplitude!r}")
        check_positive(self, "depth_scale")


@dataclass(frozen=True)
class LightingConfig:
    """One directional light with an ambient share: shade = ambient + (1 - ambient) max(0, n . l), plus an
    optional white Blinn-Phong highlight. A turning limb's shading then stays where the light puts it while its
    texture moves through it (what a matcher that assumes constant brightness gets wrong)."""

    ambient: float = 0.5  # share of the light that does not depend on the surface's direction (0.3: strong shading)
    direction: tuple[float, float, float] = (-0.35, -0.55, -0.75)  # towards the light, camera frame (up-left,
    #                                                                  in front of the subject)
    moving_deg: float = 0.0  # the light swings about the vertical by +- this over the recording (0: fixed)
    moving_period_s: float = 0.0  # ... with this period (0: the recording's duration)
    specular: float = 0.0  # strength of the highlight (0: matte), added in units of the albedo's 0..1 scale
    shininess: float = 30.0  # Blinn-Phong exponent: larger is a smaller, sharper highlight

    def __post_init__(self) -> None:
        if not 0.3 <= self.ambient <= 1.0:
            raise InputError(f"lighting.ambient: must be from 0.3 to 1, got {self.ambient!r}")
        if not np.isfinite(self.direction).all() or np.linalg.norm(self.direction) < 1e-6:
            raise InputError(f"lighting.direction: must be a non-zero vector, got {list(self.direction)!r}")
        if not 0 <= self.moving_deg <= 90:
            raise InputError(f"lighting.moving_deg: must be from 0 to 90, got {self.moving_deg!r}")
        if not self.moving_period_s >= 0:
            raise InputError(f"lighting.moving_period_s: must be zero or positive, got {self.moving_period_s!r}")
        if not 0 <= self.specular <= 1:
            raise InputError(f"lighting.specular: must be from 0 to 1, got {self.specular!r}")
        if not 1 <= self.shininess <= 1000:
            raise InputError(f"lighting.shininess: must be from 1 to 1000, got {self.shininess!r}")

    def light_at(self, frame: int, n_frames: int, fps: float) -> np.ndarray:
        """Unit direction towards the light at ``frame`` (camera frame)."""
        from ..geometry import axis_angle_matrix, normalize

        d = normalize(np.asarray(self.direction, dtype=np.float64))
        if self.moving_deg == 0:
            return d
        period = self.moving_period_s or max(n_frames / fps, 1e-9)
        angle = np.radians(self.moving_deg) * np.sin(2 * np.pi * (frame / fps) / period)
        return axis_angle_matrix(np.array([0.0, 1.0, 0.0]), angle) @ d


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
    motion: Literal["parametric", "crossing", "csv", "c3d"] = "parametric"
    motion_file: str = ""
    c3d_start_s: float = 0.0
    c3d_up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = "+z"
    c3d_distance_m: float = 0.0  # 0 = fit the arms into the image
    c3d_in_place: bool = True
    c3d_azimuth_deg: float = 0.0  # turn the subject about the vertical by this much from facing the camera
    parametric: ParametricMotion = field(default_factory=ParametricMotion)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    marker_radius_m: float = 0.02
    marker_palette: Literal["distinct", "shared"] = "distinct"
    marker_colors: tuple[MarkerColor, ...] = ()
    sleeve: Literal["textured", "plain"] = "textured"
    sleeve_contrast: float = 1.0  # the sleeve print's deviations from its mean colour, scaled: 1 a printed
    #                               fabric of modest contrast, 2 a bold print, 0.3 a faint knit
    sleeve_patch_m: float = 0.01  # the size of the print's patches: 0.005 a fine print, 0.025 a coarse one
    sleeve_relief_m: float = 0.0015
    twist_profile: Literal["rigid", "linear", "quadratic", "csv"] = "rigid"  # how the sleeve's twist varies along
    #   the forearm: rigid (all of it turns with the hand), linear (0 at the elbow to the full twist at the wrist,
    #   as a forearm's skin does), quadratic (as the square of the fraction: most of it near the wrist), csv
    #   (S_TWIST_deg@F columns of the motion CSV give it at fractions F); truth: the wrist's twist
    forearm_section: Literal["elliptic", "round"] = "elliptic"  # 36 x 28 mm semi-axes, or round (32 mm)
    forearm_taper: float = 0.0  # the forearm's section, elbow to wrist, changes by this share of its middle's:
    #   0.4 is 20 % thicker at the elbow and 20 % thinner at the wrist (a real forearm's muscle); 0: a cylinder
    hide: tuple[HideSpan, ...] = ()
    stereo: bool = False
    baseline_m: float = 0.12
    write_truth_images: bool = True

    def __post_init__(self) -> None:
        check_positive(self, "frames", "fps", "width", "height", "focal_px", "baseline_m")
        if self.motion in ("csv", "c3d") and not self.motion_file:
            raise InputError(f"motion = {self.motion!r} needs motion_file")
        if not 0.005 <= self.marker_radius_m <= 0.05:
            raise InputError(f"marker_radius_m: must be from 0.005 to 0.05 m, got {self.marker_radius_m!r}")
        if not 0.05 <= self.sleeve_contrast <= 3.0:
            raise InputError(f"sleeve_contrast: must be from 0.05 to 3, got {self.sleeve_contrast!r}")
        if not 0.003 <= self.sleeve_patch_m <= 0.05:
            raise InputError(f"sleeve_patch_m: must be from 0.003 to 0.05 m, got {self.sleeve_patch_m!r}")
        if not 0.0 <= self.forearm_taper <= 0.8:
            raise InputError(f"forearm_taper: must be from 0 (a cylinder) to 0.8, got {self.forearm_taper!r}")
        if self.twist_profile == "csv" and self.motion != "csv":
            raise InputError("twist_profile = 'csv' needs motion = 'csv' (the profile is read from its "
                             "S_TWIST_deg@F columns)")


def load_synth_config(path: str | Path | None = None, **overrides) -> SynthConfig:
    """SynthConfig from a TOML file (or defaults), then keyword overrides (dotted names allowed)."""
    data = apply_overrides(load_toml(path) if path else {}, overrides)
    return from_dict(SynthConfig, data, f"{path or 'synth config'}:")


__all__ = ["HideSpan", "LightingConfig", "MarkerColor", "ParametricMotion", "SensorConfig", "SynthConfig",
           "load_synth_config"]
