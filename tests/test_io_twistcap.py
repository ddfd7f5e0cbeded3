"""The twistcap recording layout: round trip, laziness and every bad input named in the issue."""

import tracemalloc
import warnings

import cv2
import numpy as np
import pytest

from twistcap import CameraModel, Frame, InputError
from twistcap.calib import depth_to_points
from twistcap.errors import TwistcapWarning
from twistcap.io import RecordingWriter, open_recording, write_recording

CAM = CameraModel(32, 24, 30.0, 30.0, 15.5, 11.5, depth_scale=1000.0)


def _frames(rng, n=3):
    for i in range(n):
        color = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
        depth = rng.integers(500, 3000, (24, 32)).astype(np.uint16)
        depth[0, :5] = 0
        yield i, color, depth


def _write(path, rng, n=3):
    with RecordingWriter(path, CAM, fps=15.0) as w:
        for i, color, depth in _frames(rng, n):
            w.add(i, color, depth)
    return path


def test_round_trip(tmp_path, rng):
    frames = list(_frames(np.random.default_rng(5)))
    path = _write(tmp_path / "rec", np.random.default_rng(5))
    rec = open_recording(path)
    assert len(rec) == 3 and rec.camera == CAM and rec.fps == 15.0
    for (i, color, depth), frame in zip(frames, rec):
        assert frame.index == i and frame.time_s == pytest.approx(i / 15.0)
        assert np.array_equal(frame.color, color)
        np.testing.assert_allclose(frame.points, depth_to_points(depth, CAM), equal_nan=True)
        assert np.isnan(frame.points[0, 0]).all()
        assert not frame.color.flags.writeable  # readers hand out read-only arrays


def test_write_recording_from_frames(tmp_path, rng):
    src = open_recording(_write(tmp_path / "a", rng))
    out = write_recording(tmp_path / "b", src.camera, src.fps, src)
    back = open_recording(out)
    for a, b in zip(src, back):
        assert np.array_equal(a.color, b.color)
        np.testing.assert_allclose(a.points, b.points, equal_nan=True, atol=1e-6)


def test_writer_leaves_nothing_on_failure(tmp_path, rng):
    with pytest.raises(InputError):
        with RecordingWriter(tmp_path / "rec", CAM, fps=15.0) as w:
            w.add(0, np.zeros((24, 32, 3), np.uint8), np.zeros((10, 10), np.uint16))
    assert list(tmp_path.iterdir()) == []


def test_writer_refuses_non_empty_folder(tmp_path, rng):
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "x").write_text("keep")
    with pytest.raises(InputError, match="not empty"):
        _write(tmp_path / "rec", rng)
    assert (tmp_path / "rec" / "x").read_text() == "keep"


@pytest.mark.slow
def test_memory_stays_flat_over_many_frames(tmp_path):
    # 3,000 frames of 64x48: 140 MB of decoded colour + points if anything kept them.
    cam = CameraModel(64, 48, 60.0, 60.0, 31.5, 23.5, depth_scale=1000.0)
    color = np.full((48, 64, 3), 7, np.uint8)
    depth = np.full((48, 64), 1000, np.uint16)
    with RecordingWriter(tmp_path / "long", cam, fps=30.0) as w:
        for i in range(3_000):
            w.add(i, color, depth)
    rec = open_recording(tmp_path / "long")
    assert len(rec) == 3_000
    tracemalloc.start()
    count = 0
    for frame in rec:
        count += 1
        if count == 100:
            after_100 = tracemalloc.get_traced_memory()[0]
    current, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert count == 3_000
    # Python interns each file name it parses (a few hundred bytes per file); frames are not kept.
    assert current - after_100 < 8_000_000
    assert peak < 12_000_000


# --- bad input -------------------------------------------------------------------------------------------
@pytest.fixture
def rec(tmp_path, rng):
    return _write(tmp_path / "rec", rng)


def test_missing_camera_json(rec):
    (rec / "camera.json").unlink()
    with pytest.raises(InputError, match=r"camera.json: camera.json not found"):
        open_recording(rec)


@pytest.mark.parametrize("text, message", [
    ("{not json", "malformed JSON at line 1"),
    ("[1, 2]", "expected a JSON object"),
    ('{"width": 32}', "missing field 'height'"),
    ('{"width": 32, "height": 24, "fx": "big", "fy": 1, "cx": 1, "cy": 1, "depth_scale": 1, "fps": 1}',
     "field 'fx' must be a number"),
    ('{"width": 32, "height": 24, "fx": 1, "fy": 1, "cx": 1, "cy": 1, "depth_scale": 1, "fps": 1, "fov": 3}',
     "unknown field"),
    ('{"width": 32, "height": 24, "fx": 1, "fy": 1, "cx": 1, "cy": 1, "depth_scale": 1}', "missing field 'fps'"),
    ('{"width": -3, "height": 24, "fx": 1, "fy": 1, "cx": 1, "cy": 1, "depth_scale": 1, "fps": 1}',
     "width must be a positive integer"),
])
def test_malformed_camera_json(rec, text, message):
    (rec / "camera.json").write_text(text)
    with pytest.raises(InputError, match=message) as info:
        open_recording(rec)
    assert "camera.json" in str(info.value)


def test_colour_depth_size_mismatch(rec):
    cv2.imwrite(str(rec / "depth" / "000001.png"), np.zeros((12, 16), np.uint16))
    r = open_recording(rec)
    r.read(0)
    with pytest.raises(InputError, match=r"depth/000001.png: depth image is 16x12, colour is 32x24"):
        r.read(1)


def test_colour_size_differs_from_camera(rec):
    cv2.imwrite(str(rec / "color" / "000002.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match=r"color/000002.png: colour image is 10x10, camera.json says 32x24"):
        open_recording(rec).read(2)


def test_eight_bit_depth(rec):
    cv2.imwrite(str(rec / "depth" / "000001.png"), np.zeros((24, 32), np.uint8))
    with pytest.raises(InputError, match=r"000001.png: 8-bit depth image, expected 16-bit"):
        open_recording(rec).read(1)


def test_float_depth(rec):
    (rec / "depth" / "000001.png").unlink()
    cv2.imwrite(str(rec / "depth" / "000001.tiff"), np.ones((24, 32), np.float32))
    # A .tiff is not a depth frame of this layout: frame 1 now has no depth.
    with pytest.raises(InputError, match="no matching depth image"):
        open_recording(rec)
    # A float image behind a .png name is refused when decoded.
    (rec / "depth" / "000001.png").write_bytes((rec / "depth" / "000001.tiff").read_bytes())
    with pytest.raises(InputError, match=r"000001.png: float32 depth image, expected 16-bit"):
        open_recording(rec).read(1)


def test_truncated_image_names_the_frame(rec):
    path = rec / "color" / "000001.png"
    path.write_bytes(path.read_bytes()[:-40])
    r = open_recording(rec)
    with pytest.raises(InputError, match=r"color/000001.png: colour image is truncated"):
        list(r)


def test_corrupt_image_names_the_frame(rec):
    (rec / "depth" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 20 + b"IEND\xaeB`\x82")
    with pytest.raises(InputError, match=r"depth/000002.png: depth image is corrupt"):
        list(open_recording(rec))


def test_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a recording"):
        open_recording(tmp_path / "empty")


def test_empty_colour_folder(rec):
    for f in (rec / "color").iterdir():
        f.unlink()
    with pytest.raises(InputError, match="no numbered images"):
        open_recording(rec)


def test_missing_recording(tmp_path):
    with pytest.raises(InputError, match="recording not found"):
        open_recording(tmp_path / "nope")


def test_gap_in_numbering_warns_or_fails_with_strict(tmp_path, rng):
    path = _write(tmp_path / "rec", rng, n=5)
    for sub in ("color", "depth"):
        (path / sub / "000002.png").unlink()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = open_recording(path)
    assert any(issubclass(w.category, TwistcapWarning) and "jump from 1 to 3" in str(w.message) for w in caught)
    assert [f.index for f in r] == [0, 1, 3, 4]
    assert r.read(2).time_s == pytest.approx(3 / 15.0)  # time follows the frame number, not the position
    with pytest.raises(InputError, match="jump from 1 to 3.*strict"):
        open_recording(path, strict=True)


def test_frame_type_checks_shapes():
    with pytest.raises(Exception, match="points"):
        Frame(0, 0.0, np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.float32))


def test_realsense_depth_alignment_moves_depth_into_the_colour_camera():
    """A flat wall 2 m away seen by a depth camera 5 cm to the left of the colour camera: in the colour camera the
    wall's depth is unchanged and its edge moves by fx * 0.05 / 2 = 13 px."""
    from twistcap.io.realsense import align_depth
    from twistcap.types import CameraModel

    cam = CameraModel(64, 48, 520.0, 520.0, 31.5, 23.5, depth_scale=1000.0)
    depth = np.zeros((48, 64), np.uint16)
    depth[:, 32:] = 2000  # the wall fills the right half
    aligned = align_depth(depth, cam, cam, np.eye(3), np.array([-0.05, 0.0, 0.0]))
    assert set(np.unique(aligned[aligned > 0])) == {2000}
    edge = np.argmax(aligned[24] > 0)
    assert edge == 32 - 13
