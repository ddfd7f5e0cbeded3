"""Procedural textures and relief maps (deterministic for a seed, periodic so cylinders wrap)."""

from __future__ import annotations

import cv2
import numpy as np


def periodic_noise(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Smooth random field, zero mean, unit std, periodic in both axes (Gaussian-filtered white noise)."""
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]  # real input: half the spectrum, half the work of a full FFT
    kernel = np.exp(-2.0 * (np.pi * scale_px) ** 2 * (fx**2 + fy**2))
    field = np.fft.irfft2(np.fft.rfft2(white) * kernel, s=shape)
    field -= field.mean()
    return (field / (field.std() + 1e-12)).astype(np.float32)


def hsv_to_rgb01(hsv: np.ndarray) -> np.ndarray:
    """OpenCV HSV (H 0..179, S, V 0..255), shape (..., 3) -> RGB floats in 0..1."""
    hsv = np.asarray(hsv, dtype=np.float64).reshape(-1, 1, 3)
    rgb = cv2.cvtColor(np.clip(np.rint(hsv), 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
    return (rgb.reshape(-1, 3) / 255.0).astype(np.float32)


def patch_texture(rng: np.random.Generator, shape: tuple[int, int], *, n_colors: int = 6, scale_px: float = 12.0,
                  max_saturation: int = 70, value_range: tuple[int, int] = (70, 230),
                  shading_std: float = 0.12, hue_range: tuple[float, float] = (0.0, 180.0)) -> np.ndarray:
    """Fabric-like texture: blotchy patches of low-saturation colours with soft lightness variation.

    Returns (H, W, 3) float32 RGB albedo in 0..1. Low saturation keeps marker colours distinct.
    """
    fields = np.stack([periodic_noise(rng, shape, scale_px) for _ in range(n_colors)])
    label = np.argmax(fields, axis=0)
    hues = rng.uniform(hue_range[0], hue_range[1], n_colors) % 180
    sats = rng.uniform(0.15 * max_saturation, max_saturation, n_colors)
    vals = np.linspace(value_range[0], value_range[1], n_colors)
    rng.shuffle(vals)
    palette = hsv_to_rgb01(np.stack([hues, sats, vals], axis=-1))
    image = palette[label]
    # Soften patch borders a little (printed fabric), wrapping so the texture stays periodic.
    image = cv2.GaussianBlur(np.pad(image, ((4, 4), (4, 4), (0, 0)), mode="wrap"), (0, 0), 1.2)[4:-4, 4:-4]
    light = 1.0 + shading_std * periodic_noise(rng, shape, scale_px * 0.5)
    return np.clip(image * light[..., None], 0.0, 1.0).astype(np.float32)


def relief_map(rng: np.random.Generator, shape: tuple[int, int], *, amplitude_m: float, scale_px: float = 18.0,
               n_folds: int = 5) -> np.ndarray:
    """Sleeve relief (metres, (H, W) float32): a few soft folds around the limb plus random bumps.

    Rows run along the limb, columns around it (periodic).
    """
    if amplitude_m <= 0:
        return np.zeros(shape, dtype=np.float32)
    rows = np.arange(shape[0])[:, None] / shape[0]
    cols = np.arange(shape[1])[None, :] / shape[1]
    folds = np.zeros(shape)
    for _ in range(n_folds):
        k_around = rng.integers(0, 3)
        freq = rng.uniform(2.0, 6.0)
        folds += np.sin(2 * np.pi * (freq * rows + k_around * cols) + rng.uniform(0, 2 * np.pi))
    folds /= np.abs(folds).max() + 1e-12
    bumps = periodic_noise(rng, shape, scale_px)
    bumps /= np.abs(bumps).max() + 1e-12
    return (amplitude_m * (0.6 * folds + 0.4 * bumps)).astype(np.float32)


def sample_bilinear(texture: np.ndarray, rows: np.ndarray, cols: np.ndarray, *, wrap_cols: bool = True,
                    wrap_rows: bool = False) -> np.ndarray:
    """Bilinear lookup at fractional (row, col) texel coordinates (texel centres at integers)."""
    h, w = texture.shape[:2]
    r0 = np.floor(rows).astype(np.int64)
    c0 = np.floor(cols).astype(np.int64)
    fr = (rows - r0).astype(np.float32)
    fc = (cols - c0).astype(np.float32)
    if wrap_rows:
        r0, r1 = r0 % h, (r0 + 1) % h
    else:
        r1 = np.clip(r0 + 1, 0, h - 1)
        r0 = np.clip(r0, 0, h - 1)
    if wrap_cols:
        c0, c1 = c0 % w, (c0 + 1) % w
    else:
        c1 = np.clip(c0 + 1, 0, w - 1)
        c0 = np.clip(c0, 0, w - 1)
    if texture.ndim == 3:
        fr = fr[:, None]
        fc = fc[:, None]
    top = texture[r0, c0] * (1 - fc) + texture[r0, c1] * fc
    bottom = texture[r1, c0] * (1 - fc) + texture[r1, c1] * fc
    return top * (1 - fr) + bottom * fr


def sleeve_print(rng: np.random.Generator, contrast: float = 1.0, patch_m: float = 0.01) -> np.ndarray:
    """A forearm sleeve's print, (512, 512, 3) RGB albedo in 0..1: 512 texels around the sleeve (~0.4 mm) and
    along it (~0.5 mm), multicoloured patches of about ``patch_m`` (22 texels for 1 cm), their deviations from
    the mean colour scaled by ``contrast``."""
    texture = patch_texture(rng, (512, 512), n_colors=7, scale_px=22.0 * patch_m / 0.01, max_saturation=70,
                            shading_std=0.15)
    mean = texture.mean(axis=(0, 1))
    return np.clip(mean + contrast * (texture - mean), 0.0, 1.0)
