"""The image readers against PNG and JPEG files written by another library (Pillow): every PNG colour type
comes back in the project's conventions, RGB order and (H, W, 3) for colour, (H, W) uint16 for depth."""

import io

import numpy as np
import pytest
from PIL import Image

from twistcap.errors import InputError
from twistcap.io import images


@pytest.fixture
def rgb():
    return np.random.default_rng(3).integers(0, 256, (24, 32, 3), dtype=np.uint8)


def _save(tmp_path, image: Image.Image, name="x.png", **kw):
    path = tmp_path / name
    buf = io.BytesIO()
    image.save(buf, format="PNG" if name.endswith(".png") else "JPEG", **kw)
    path.write_bytes(buf.getvalue())
    return path


def test_rgb_png_reads_in_rgb_order(tmp_path, rgb):
    out = images.read_color(_save(tmp_path, Image.fromarray(rgb)))
    np.testing.assert_array_equal(out, rgb)
    assert out.flags.c_contiguous


def test_rgba_png_drops_the_alpha(tmp_path, rgb):
    rgba = np.dstack([rgb, rgb[..., :1]])
    out = images.read_color(_save(tmp_path, Image.fromarray(rgba)))
    np.testing.assert_array_equal(out, rgb)
    assert out.flags.c_contiguous


def test_palette_png_is_expanded(tmp_path, rgb):
    image = Image.fromarray(rgb).quantize(16)
    out = images.read_color(_save(tmp_path, image))
    np.testing.assert_array_equal(out, np.asarray(image.convert("RGB")))


@pytest.mark.parametrize("mode", ["L", "LA"])
def test_grey_png_reads_as_grey_and_as_three_equal_channels(tmp_path, rgb, mode):
    grey = rgb[..., 0]
    data = grey if mode == "L" else np.dstack([grey, rgb[..., 1]])
    path = _save(tmp_path, Image.fromarray(data, mode))
    np.testing.assert_array_equal(images.read_gray(path), grey)
    np.testing.assert_array_equal(images.read_color(path), np.dstack([grey] * 3))


def test_grey_of_a_colour_png_weighs_green_most(tmp_path):
    pure = np.zeros((4, 4, 3), np.uint8)
    pure[..., 1] = 200  # green; read in the wrong order it would weigh as blue (0.114) or red (0.299)
    assert images.read_gray(_save(tmp_path, Image.fromarray(pure)))[0, 0] == round(0.587 * 200)


def test_sixteen_bit_depth_keeps_its_values(tmp_path):
    depth = np.random.default_rng(4).integers(0, 65536, (24, 32)).astype(np.uint16)
    out = images.read_depth(_save(tmp_path, Image.fromarray(depth)))
    assert out.dtype == np.uint16 and out.dtype.isnative
    np.testing.assert_array_equal(out, depth)


def test_jpeg_reads_in_rgb_order(tmp_path):
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 0] = 220
    out = images.read_color(_save(tmp_path, Image.fromarray(red), "x.jpg", quality=95))
    assert out[8, 8, 0] > 200 and out[8, 8, 1:].max() < 20


def test_a_damaged_png_body_is_one_input_error(tmp_path, rgb):
    path = _save(tmp_path, Image.fromarray(rgb))
    data = bytearray(path.read_bytes())
    data[60:200] = bytes(140)  # inside the image data; the end chunk stays
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="x.png: colour image is corrupt"):
        images.read_color(path)
