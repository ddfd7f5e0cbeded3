"""Image files: strict decoding (truncated or corrupt files are errors) and atomic writing."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import imagecodecs
import numpy as np

from ..errors import InputError

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: {what} file not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what} file ({exc.strerror})") from None
    if not data:
        raise InputError(f"{path}: {what} file is empty")
    return data


def _decode(path: Path, data: bytes, what: str) -> np.ndarray:
    """Decode image bytes with channels in RGB(A) order; a grey image with alpha comes back grey."""
    # libpng and libjpeg decode a truncated file silently in some builds; check the end markers first.
    if data.startswith(_PNG_MAGIC):
        if not data.rstrip(b"\0").endswith(_PNG_END):
            raise InputError(f"{path}: {what} image is truncated (no PNG end chunk)")
        # imagecodecs' libpng has the SIMD filters that OpenCV's wheels leave out: a 640x480 colour frame
        # decodes in two thirds of the time, and decoding is a third of a run's CPU.
        try:
            image = imagecodecs.png_decode(data)
        except Exception:  # imagecodecs raises PngError, and other errors for some damaged headers
            image = None
    else:
        if data.startswith(b"\xff\xd8") and b"\xff\xd9" not in data[-64:]:
            raise InputError(f"{path}: {what} image is truncated (no JPEG end marker)")
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if image is not None and image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if image is None:
        raise InputError(f"{path}: {what} image is corrupt or not an image")
    if image.ndim == 3 and image.shape[2] == 2:  # grey and alpha: the alpha is not used
        image = image[..., 0]
    return image


def _read_8bit(path: Path, what: str) -> np.ndarray:
    image = _decode(path, _read_bytes(path, what), what)
    if image.dtype != np.uint8:
        raise InputError(f"{path}: the image must be 8-bit, got {image.dtype}")
    return image


def read_color(path: str | os.PathLike) -> np.ndarray:
    """Read an 8-bit colour image as (H, W, 3) uint8 RGB. Grey images are expanded to three channels."""
    image = _read_8bit(Path(path), "colour")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(image, cv2.COLOR_RGBA2RGB) if image.shape[2] == 4 else image


def read_gray(path: str | os.PathLike) -> np.ndarray:
    """Read an 8-bit image as (H, W) uint8 grey."""
    image = _read_8bit(Path(path), "image")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGBA2GRAY if image.shape[2] == 4 else cv2.COLOR_RGB2GRAY)
    return image


def _read_one_channel(path: str | os.PathLike, what: str) -> np.ndarray:
    path = Path(path)
    image = _decode(path, _read_bytes(path, what), what)
    if image.ndim != 2:
        raise InputError(f"{path}: {what} image must have one channel, got {image.shape[2]}")
    return image


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG as (H, W) uint16 (raw sensor units)."""
    image = _read_one_channel(path, "depth")
    if image.dtype != np.uint16:
        kind = "8-bit" if image.dtype == np.uint8 else f"{image.dtype}"
        raise InputError(f"{Path(path)}: {kind} depth image, expected 16-bit (uint16)")
    return image


def read_label_png(path: str | os.PathLike) -> np.ndarray:
    """Read an 8- or 16-bit single-channel PNG without conversion."""
    return _read_one_channel(path, "label")


def encode_png(image: np.ndarray, *, rgb: bool = False, compression: int = 1) -> bytes:
    """PNG bytes of an (H, W) uint8/uint16 or (H, W, 3) uint8 image (``rgb=True``: input is RGB)."""
    if rgb:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise InputError("could not encode PNG")
    return buf.tobytes()


def write_png(path: str | os.PathLike, image: np.ndarray, *, rgb: bool = False) -> None:
    """Write a PNG atomically (temporary name, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(encode_png(image, rgb=rgb))
    os.replace(tmp, path)
