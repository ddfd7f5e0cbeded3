"""Simulated sensor effects applied to a noise-free render."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.special import ndtri


def lighting_gain(frame: int, n_frames: int, fps: float, config) -> float:
    """Global lighting gain 1 + a * sin(2 pi t / period) (period 0 = the sequence duration)."""
    period = config.gain_period_s or max(n_frames / fps, 1e-9)
    return 1.0 + config.gain_amplitude * float(np.sin(2 * np.pi * (frame / fps) / period))


class NoiseBank:
    """Gaussian noise drawn once and served as randomly offset, randomly signed crops.

    Drawing 1.2 M fresh normals per frame costs more than the rest of the sensor model; a random crop
    of a larger pre-drawn field is uncorrelated with the scene and with the previous frame's crop.
    """

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int], channels: int = 4, pad: int = 64) -> None:
        self.shape = shape
        self.pad = pad
        self.field = rng.standard_normal((shape[0] + pad, shape[1] + pad, channels), dtype=np.float32)

    def draw(self, rng: np.random.Generator, channels: int) -> np.ndarray:
        """(H, W, channels) float32 standard normal noise (a view; do not modify)."""
        oy, ox = rng.integers(0, self.pad, 2)
        c0 = int(rng.integers(0, self.field.shape[2] - channels + 1))
        crop = self.field[oy:oy + self.shape[0], ox:ox + self.shape[1], c0:c0 + channels]
        return crop if rng.random() < 0.5 else -crop


def noisy_depth(depth: np.ndarray, config, rng: np.random.Generator, bank: NoiseBank | None = None) -> np.ndarray:
    """Depth in metres (float32, NaN invalid) with noise, edge effects and holes.

    ``depth`` is the true depth, inf where nothing was hit.
    """
    z = depth.astype(np.float32, copy=True)
    z[~np.isfinite(z)] = np.nan
    if config.edge_jump_m > 0:
        # Max/min over the 4-neighbourhood (inf where nothing was hit) by grey dilation and erosion.
        zi = np.where(np.isfinite(z), z, np.float32(1e4))
        kernel = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        far = cv2.dilate(zi, kernel)
        near = cv2.erode(zi, kernel)
        edge = np.maximum(far - zi, zi - near) > config.edge_jump_m
        if config.edge_mode == "mixed":
            z = np.where(edge & (far > zi) & (far < 1e4), 0.5 * (zi + far), z)
        else:
            z[edge] = np.nan
    if config.depth_noise_k > 0:
        noise = bank.draw(rng, 1)[..., 0] if bank is not None else rng.standard_normal(z.shape, dtype=np.float32)
        sigma = config.depth_noise_correlation_px
        if sigma > 0:
            # Correlated, still unit variance: a Gaussian blur of unit white noise has std 1 / (2 sqrt(pi) sigma).
            noise = cv2.GaussianBlur(noise, (0, 0), sigma) * np.float32(2.0 * np.sqrt(np.pi) * sigma)
        z = z + noise * (np.float32(config.depth_noise_k) * z * z)
    if config.hole_fraction > 0:
        field = cv2.GaussianBlur(rng.standard_normal(z.shape, dtype=np.float32), (0, 0), 2.5)
        # A Gaussian blur of unit white noise has std 1 / (2 sqrt(pi) sigma).
        threshold = ndtri(1.0 - config.hole_fraction) / (2.0 * np.sqrt(np.pi) * 2.5)
        z[field > threshold] = np.nan
    return z


def noisy_color(color: np.ndarray, gain: float, config, rng: np.random.Generator,
                bank: NoiseBank | None = None) -> np.ndarray:
    """Shaded colour (float 0..1) -> uint8 RGB with gain and Gaussian noise."""
    c = color * np.float32(255.0 * gain)
    if config.color_noise > 0:
        noise = bank.draw(rng, 3) if bank is not None else rng.standard_normal(c.shape, dtype=np.float32)
        c += noise * np.float32(config.color_noise)
    return np.clip(np.rint(c), 0, 255).astype(np.uint8)
