"""TUM RGB-D layout: association by timestamp, intrinsics presets, real TUM frames."""

import cv2
import numpy as np
import pytest

from twistcap import InputError
from twistcap.io import TUM_PRESETS, associate, open_recording

from .conftest import shared_data


def _tum(tmp_path, rgb_times, depth_times, *, camera_json=True):
    root = tmp_path / "tum"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    lines_rgb = ["# colour images", "# file: 'x'", "# timestamp filename"]
    lines_depth = ["# depth maps"]
    for k, t in enumerate(rgb_times):
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.full((4, 6, 3), k, np.uint8))
        lines_rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
    for k, t in enumerate(depth_times):
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.full((4, 6), 5000 + k, np.uint16))
        lines_depth.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines_rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(lines_depth) + "\n")
    if camera_json:
        (root / "camera.json").write_text('{"width": 6, "height": 4, "fx": 5, "fy": 5, "cx": 2.5, "cy": 1.5}')
    return root


def test_associate_nearest_one_to_one():
    rgb = np.array([0.000, 0.033, 0.066, 0.100])
    depth = np.array([0.002, 0.032, 0.036, 0.200])
    # 0.033 pairs with 0.032 (closest); 0.036 is then taken by 0.066 only with a 40 ms window.
    assert associate(rgb, depth, 0.02) == [(0, 0), (1, 1)]
    assert associate(rgb, depth, 0.04) == [(0, 0), (1, 1), (2, 2)]


def test_tum_recording_pairs_and_times(tmp_path):
    root = _tum(tmp_path, [10.0, 10.033, 10.066, 10.5], [10.004, 10.030, 10.070, 11.0])
    rec = open_recording(root)
    assert len(rec) == 3 and rec.describe()["unmatched_colour_frames"] == 1
    frames = list(rec)
    assert [f.time_s for f in frames] == pytest.approx([0.0, 0.033, 0.066])
    # Depth scale 5000 by default: value 5000 + k -> 1 + k / 5000 metres, paired with colour k.
    assert [float(f.points[0, 0, 2]) for f in frames] == pytest.approx([1.0, 1.0002, 1.0004], abs=1e-6)
    assert [int(f.color[0, 0, 0]) for f in frames] == [0, 1, 2]
    assert rec.describe()["first_timestamp"] == pytest.approx(10.0)


def test_association_window_is_configurable(tmp_path):
    root = _tum(tmp_path, [1.0, 2.0], [1.015, 2.03])
    assert len(open_recording(root)) == 1
    assert len(open_recording(root, max_dt_s=0.05)) == 2
    with pytest.raises(InputError, match="no colour frame has a depth frame within 5 ms"):
        open_recording(root, max_dt_s=0.005)


def test_tum_needs_intrinsics(tmp_path):
    root = _tum(tmp_path, [1.0], [1.0], camera_json=False)
    with pytest.raises(InputError, match=r"camera preset \(tum-fr1"):
        open_recording(root)
    for name in TUM_PRESETS:
        assert open_recording(root, camera=name).camera == TUM_PRESETS[name]
    with pytest.raises(InputError, match="preset .kinect. is unknown"):
        open_recording(root, camera="kinect")


def test_tum_malformed_list(tmp_path):
    root = _tum(tmp_path, [1.0], [1.0])
    (root / "rgb.txt").write_text("# header\nnot-a-number rgb/x.png\n")
    with pytest.raises(InputError, match=r"rgb.txt:2: expected 'timestamp filename'"):
        open_recording(root)


def test_tum_groundtruth(tmp_path):
    root = _tum(tmp_path, [1.0], [1.0])
    (root / "groundtruth.txt").write_text("# gt\n1.0 0 0 0 0 0 0 1\n1.1 0 0 1 0 0 0 1\n")
    assert open_recording(root).describe()["groundtruth_poses"] == 2


def test_real_tum_frame_through_the_reader_has_the_files_depths(tmp_path):
    """The real frame as a TUM folder: the reader's point map holds the depths the file stores, in metres
    (TUM's 5000 units per metre; the values below were read off the PNG once, independently of twistcap)."""
    import shutil

    folder = shared_data("rgbd", "tum_single")
    root = tmp_path / "tum"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    shutil.copy(folder / "TUM_color.png", root / "rgb" / "1.000000.png")
    shutil.copy(folder / "TUM_depth.png", root / "depth" / "1.000000.png")
    (root / "rgb.txt").write_text("1.000000 rgb/1.000000.png\n")
    (root / "depth.txt").write_text("1.000000 depth/1.000000.png\n")
    frame = open_recording(root, camera="tum-fr2").read(0)
    assert frame.points.shape == (480, 640, 3) and frame.color.dtype == np.uint8
    for (v, u), metres in (((240, 320), 2.184), ((100, 100), 2.241), ((400, 500), 2.333)):
        assert frame.points[v, u, 2] == pytest.approx(metres, abs=1e-6)
    fr2 = TUM_PRESETS["tum-fr2"]
    assert frame.points[240, 320, 0] == pytest.approx((320 - fr2.cx) / fr2.fx * 2.184, rel=1e-3)
