"""Live capture from a RealSense, with a pyrealsense2 software_device standing in for the camera, and the file
its recorder writes read back by `run`."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from twistcap import load_config, open_recording, run
from twistcap.cli import main
from twistcap.io.results import read_markers_csv
from twistcap.live import capture

from .conftest import HALF_SIZE, make_recording

pytestmark = pytest.mark.slow

# ImportError too: the package installs on a machine without libusb, and then fails to load
rs = pytest.importorskip("pyrealsense2", exc_type=ImportError,
                         reason="pyrealsense2 (the optional extra twistcap[realsense]) is missing or cannot load")


@pytest.fixture(scope="module")
def replay_recording(tmp_path_factory):
    """40 frames of the default two-arm scene, half size."""
    return make_recording(tmp_path_factory.mktemp("live"), "rec", frames=40, **HALF_SIZE)


def test_no_realsense_connected_is_one_line_and_exit_2(replay_recording, tmp_path, capsys):
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense is connected")
    code = main(["live", "realsense", "--config", str(replay_recording / "markers.toml"), "--out", str(tmp_path / "o")])
    assert code == 2
    assert "no RealSense device connected" in capsys.readouterr().err


def test_realsense_live_path_and_its_recording_read_back_by_run(tmp_path):
    from twistcap.calib.camera import points_to_depth
    from twistcap.io.realsense import SoftwareCamera
    from twistcap.live import RealSenseSource

    source_folder = make_recording(tmp_path, "rec", frames=20, **HALF_SIZE)
    recording = open_recording(source_folder)
    config = load_config(source_folder / "markers.toml")
    camera = SoftwareCamera(recording.camera, recording.fps)
    bag = tmp_path / "capture.db3"
    source = RealSenseSource(device=camera.device, width=None, height=None, fps=None, record=bag)
    frames = list(recording.frames())

    def feed():  # the "camera": frames at 30 fps on a clock, once the capture runs
        source.started.wait(timeout=60)
        time.sleep(0.2)
        t0 = time.monotonic()
        for k, f in enumerate(frames):
            time.sleep(max(0.0, t0 + k / recording.fps - time.monotonic()))
            camera.push(f.index, f.time_s, np.asarray(f.color), points_to_depth(f.points, recording.camera))

    feeder = threading.Thread(target=feed)
    stop = threading.Event()
    feeder.start()
    threading.Thread(target=lambda: (feeder.join(), time.sleep(1.0), stop.set())).start()
    live = capture(source, config, tmp_path / "live", stop=stop)
    feeder.join()
    assert live.session["live"]["frames_captured"] == len(frames)  # frames lost in the driver count too
    _, _, _, data = read_markers_csv(tmp_path / "live" / "markers.csv")
    assert data["tracked"].mean() > 0.95
    assert bag.exists()

    # The layout run reads: rs.recorder's file, played back frame by frame. librealsense's playback may lose a
    # frame on a busy machine (librealsense#6887; the file holds them all): open again, up to three times.
    for _ in range(3):
        played = open_recording(bag)
        if len(played) == len(frames):
            break
    assert played.kind == "realsense" and len(played) == len(frames)
    assert played.camera.fx == pytest.approx(recording.camera.fx)
    np.testing.assert_array_equal(played.read(12).color, played.read(12).color)  # a frame re-read is that frame
    assert not np.array_equal(played.read(12).color, played.read(3).color)  # ... after going back, too
    left_open = subprocess.run([sys.executable, "-c", f"import twistcap; twistcap.open_recording({str(bag)!r}).read(5)"],
                               capture_output=True, text=True)
    assert left_open.returncode == 0, left_open.stderr  # a playback left open at exit used to abort Python
    from_bag = run(played, config, tmp_path / "from_bag")
    from_folder = run(recording, config, tmp_path / "from_folder")
    np.testing.assert_allclose(from_bag.markers, from_folder.markers, atol=1e-4, equal_nan=True)  # 0.1 mm
    # A worker process (decoder, link) forked while a recording with an open playback waits for the collector
    # must not collect it: librealsense's destructor waits on a lock of a thread the fork did not copy.
    _collect_in_a_forked_worker(open_recording(bag))


def _collect_in_a_forked_worker(recording) -> None:
    import gc
    import multiprocessing

    from twistcap._fork import start

    recording.read(3)  # its playback open
    recording.cycle = recording  # garbage only for the cycle collector, which a child may run first
    gc.disable()
    try:
        del recording
        child = multiprocessing.get_context("fork").Process(target=gc.collect)  # what a worker may do first
        start(child)
        child.join(timeout=30)
    finally:
        gc.enable()
    hung = child.is_alive()
    if hung:
        child.kill()
        child.join()
    gc.collect()  # here, in the process that opened it, the playback is closed
    assert not hung and child.exitcode == 0
