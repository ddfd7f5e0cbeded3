"""flows.npz, the report page's contents and the overlay video (the page in a browser: test_report_browser.py)."""

from __future__ import annotations

import json
import zipfile

import cv2
import numpy as np
import pytest

from twistcap import load_config, open_recording, run
from twistcap.cli import main
from twistcap.io.flows import read_flows
from twistcap.report import write_overlay, write_report

from .conftest import make_recording

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    rec = make_recording(root, "rec", frames=16)
    result = run(open_recording(rec), load_config(rec / "markers.toml"), root / "out")
    return rec, root / "out", result


def test_flows_file_holds_each_frames_flows_kept_flags_votes_and_windows(finished):
    rec, out, result = finished
    flows = read_flows(out / "flows.npz")
    assert sorted(flows["links"].tolist()) == ["L_FOREARM", "R_FOREARM"]
    assert flows["windows"].shape == (16, 6, 4) and (flows["windows"][:, :, 0] >= 0).all()
    frames = flows["R_FOREARM.frame"]
    assert len(frames) == 15  # every frame after the first
    sizes = np.diff(flows["R_FOREARM.offsets"])
    assert sizes.max() <= 80 and (flows["R_FOREARM.valid_total"] >= sizes).all()
    # Each frame's kept share in the file is the estimate's own (the decimation is even, not biased).
    from twistcap import process

    shares = {}
    for r in process(open_recording(rec), load_config(rec / "markers.toml")):
        for e in r.twist:
            if e.link == "R_FOREARM" and e.flow is not None and e.flow.valid.any():
                shares[r.index] = e.kept[e.flow.valid].mean()
    offsets, kept = flows["R_FOREARM.offsets"], flows["R_FOREARM.kept"]
    for k, frame in enumerate(frames):
        assert kept[offsets[k]:offsets[k + 1]].mean() == pytest.approx(shares[int(frame)], abs=0.1)
    votes = flows["R_FOREARM.votes"]
    assert votes.shape == (15, 6) and (votes >= 0).all()
    R = flows["R_FOREARM.link_frame"]
    np.testing.assert_allclose(np.einsum("kij,kil->kjl", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)


def test_report_has_the_viewer_data_the_scores_and_the_configuration(finished, tmp_path):
    rec, out, _ = finished
    main(["eval", str(out), "--truth", str(rec)])
    page = write_report(out).read_text()
    data = json.loads(page.split("<script id='twistcap-data' type='application/json'>")[1].split("</script>")[0])
    assert data["frames"] == 16 and data["names"][0] == "R_SHOULDER"
    assert set(data["flows"]) == {"L_FOREARM", "R_FOREARM"} and set(data["truth_palms"]) == {"L_FOREARM", "R_FOREARM"}
    assert "gain" in page and "Time per frame" in page and "[[marker]]" in page
    assert "http://" not in page.split("<body>")[1] and "https://" not in page.split("<body>")[1]


def test_overlay_video_decodes_to_every_processed_frame(finished, tmp_path):
    rec, out, result = finished
    for encoder in ("ffmpeg", "opencv"):
        path = write_overlay(out, out=tmp_path / f"{encoder}.mp4", encoder=encoder)
        cap = cv2.VideoCapture(str(path))
        n = 0
        while cap.read()[0]:
            n += 1
        assert n == result.session["frames_processed"], encoder
    folder = write_overlay(out, out=tmp_path / "frames.mp4", encoder="png")
    assert len(list(folder.glob("*.png"))) == 16
    assert not list(tmp_path.glob("*.part*"))


def test_report_and_overlay_on_bad_input_are_one_line_and_exit_2(finished, tmp_path, capsys):
    _, out, _ = finished
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty)]) == 2
    assert "holds no finished run" in capsys.readouterr().err
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    for name in ("session.json", "markers.csv", "twist.csv", "palm.csv"):
        (damaged / name).write_bytes((out / name).read_bytes())
    (damaged / "flows.npz").write_bytes((out / "flows.npz").read_bytes()[:500])
    assert main(["report", str(damaged)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "damaged flows file" in err[0]
    with zipfile.ZipFile(damaged / "flows.npz", "w") as z:
        z.writestr("format_version.npy", b"junk")
    assert main(["overlay", str(damaged)]) == 2
    assert "flows" in capsys.readouterr().err


def test_the_drawn_frame_marks_tracked_hidden_and_lost_markers_apart():
    """Tracked markers get a green ring, hidden ones (followed, not reported) an orange one, lost ones a label at
    their window; the colour image itself is left alone."""
    from twistcap.report.draw import HIDDEN, TRACKED, draw_frame
    from twistcap.types import CameraModel, MarkerObservation

    camera = CameraModel(200, 120, 200.0, 200.0, 99.5, 59.5)
    color = np.zeros((120, 200, 3), np.uint8)
    nan3 = np.full(3, np.nan)
    markers = [MarkerObservation("A", np.array([0.0, 0.0, 1.0]), np.array([40.0, 60.0]), 50, "tracked"),
               MarkerObservation("B", np.array([0.1, 0.0, 1.0]), np.array([120.0, 60.0]), 50, "hidden"),
               MarkerObservation("C", nan3, np.full(2, np.nan), 0, "lost", window=(150, 200, 0, 40))]
    image = draw_frame(color, markers, [], camera)
    assert not color.any()
    assert tuple(image[60, 44].tolist()) == TRACKED and tuple(image[60, 124].tolist()) == HIDDEN  # rings, radius 4
    label = image[:40, 150:].reshape(-1, 3).astype(int)  # the lost marker's label, in its window
    assert (label[:, 0] > 2 * label[:, 1]).sum() > 20  # red text (LOST)
