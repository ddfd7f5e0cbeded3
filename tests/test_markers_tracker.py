"""The marker tracker on synthetic recordings with known marker centres."""

import warnings
from dataclasses import replace

import cv2
import numpy as np
import pytest

from twistcap import InputError
from twistcap.config import load_session_config, load_toml, to_toml
from twistcap.errors import TwistcapWarning
from twistcap.io import open_recording
from twistcap.markers import FullFrameDetector, MarkerTracker
from twistcap.pipeline import track
from twistcap.synth import SynthTruth


def run_tracker(path, cls=MarkerTracker, **changes):
    rec, truth = open_recording(path), SynthTruth(path)
    config = replace(load_session_config(path / "markers.toml"), **changes)
    tracker = cls(config, rec.camera)
    obs = [tracker.update(frame) for frame in rec]
    pos = np.array([[o.position for o in frame] for frame in obs])
    tracked = np.array([[o.tracked for o in frame] for frame in obs])
    return tracker, truth, pos, tracked


def test_positions_within_a_millimetre(marker_recording):
    """Under a window-matching sensor's correlated depth noise: the causal per-frame filter (the tracker's own
    output, what live capture reports) within 1.6 mm, the two-way smoothed positions of ``run`` within 0.8 mm."""
    _, truth, pos, tracked = run_tracker(marker_recording)
    visible = truth.marker_n_px >= 15
    assert tracked[visible].mean() >= 0.99
    err = np.linalg.norm(pos - truth.marker_centres, axis=2)[tracked]
    assert np.sqrt(np.mean(err**2)) < 0.0016
    result = track(open_recording(marker_recording), load_session_config(marker_recording / "markers.toml"))
    ok = np.isfinite(result.markers).all(axis=2)
    smoothed = np.linalg.norm(result.markers - truth.marker_centres[result.frames], axis=2)[ok]
    assert np.sqrt(np.mean(smoothed ** 2)) < 0.0008
    # The surface centroid without the bias correction is off by about 2R/3.
    _, _, raw, raw_tracked = run_tracker(marker_recording, marker_radius_m=None)
    raw_err = np.linalg.norm(raw - truth.marker_centres, axis=2)[raw_tracked]
    assert 0.011 < np.median(raw_err) < 0.016


def test_hidden_marker_is_lost_then_reacquired(marker_recording):
    tracker, truth, pos, tracked = run_tracker(marker_recording)
    k = truth.marker_names.index("R_WRIST")
    assert not tracked[15:25, k].any()
    assert np.isnan(pos[15:25, k]).all()  # never invented
    first_visible = 25
    assert tracked[first_visible:first_visible + 2, k].any()  # re-acquired within 2 frames
    assert tracked[first_visible + 2:, k].all()


def test_window_grows_while_lost(marker_recording):
    rec = open_recording(marker_recording)
    tracker = MarkerTracker(load_session_config(marker_recording / "markers.toml"), rec.camera)
    sizes = []
    for i, frame in enumerate(rec.frames(0, 24)):
        tracker.update(frame)
        u0, u1, v0, v1 = tracker._window(tracker.states[2])  # R_WRIST
        sizes.append((u1 - u0) * (v1 - v0))
    lost = sizes[15:24]
    assert lost[1] > lost[0] > 2 * sizes[10]  # grows while lost ...
    assert lost[-1] == rec.camera.width * rec.camera.height  # ... and after full_search_after frames: everywhere


@pytest.mark.parametrize("gap", [4, 10, 14])  # frames 0..14: R_WRIST hides from 15
def test_frames_dropped_right_after_the_first_keep_every_marker(marker_recording, gap):
    """Live capture may drop several frames straight after the first, before any velocity is known: the
    window allows for the motion of the frames dropped, so no marker is lost there."""
    rec, truth = open_recording(marker_recording), SynthTruth(marker_recording)
    tracker = MarkerTracker(load_session_config(marker_recording / "markers.toml"), rec.camera)
    for f in (0, gap, 2 * gap)[: 1 + 14 // gap]:
        observed = tracker.update(rec.read(f))
        assert all(o.tracked for o in observed), (f, [o.name for o in observed if not o.tracked])
        got = np.array([o.position for o in observed])
        assert np.abs(got - truth.marker_centres[f]).max() < 0.01


@pytest.mark.slow
def test_same_colour_on_both_arms_keeps_identities(crossing_recording):
    _, truth, pos, tracked = run_tracker(crossing_recording)
    centres = truth.marker_centres
    d = np.linalg.norm(pos[:, :, None, :] - centres[:, None, :, :], axis=3)  # (T, est, true)
    nearest = np.argmin(np.where(np.isnan(d), np.inf, d), axis=2)
    own = np.arange(len(truth.marker_names))[None, :]
    assert (nearest == own)[tracked].all()
    visible = truth.marker_n_px >= 15
    assert tracked[visible].mean() >= 0.99
    # The wrists really come close: within three marker radii.
    k1, k2 = truth.marker_names.index("R_WRIST"), truth.marker_names.index("L_WRIST")
    assert np.linalg.norm(centres[:, k1] - centres[:, k2], axis=1).min() < 0.075


def test_full_frame_baseline_swaps_shared_colours(crossing_recording):
    # Without prediction, left-to-right order mislabels the wrists once they have crossed.
    _, truth, pos, tracked = run_tracker(crossing_recording, FullFrameDetector)
    d = np.linalg.norm(pos[:, :, None, :] - truth.marker_centres[:, None, :, :], axis=3)
    nearest = np.argmin(np.where(np.isnan(d), np.inf, d), axis=2)
    assert (nearest != np.arange(6)[None, :])[tracked].sum() > 0


def test_adaptive_thresholds_follow_lighting_change(marker_recording):
    # V ranges fitted tightly to the first frame: the brightest 40 % of each marker's pixels.
    base = load_session_config(marker_recording / "markers.toml")
    rec, truth = open_recording(marker_recording), SynthTruth(marker_recording)
    hsv0 = cv2.cvtColor(np.ascontiguousarray(rec.read(0).color), cv2.COLOR_RGB2HSV)
    labels = truth.labels(0)
    narrow = []
    for m in base.marker:
        v_low = int(np.percentile(hsv0[labels == truth.primitive_names.index(m.name) + 1][:, 2], 60))
        narrow.append(replace(m, hsv_low=(m.hsv_low[0], m.hsv_low[1], v_low)))
    detected = {}
    for rate in (0.0, 0.5):
        config = replace(base, marker=tuple(narrow), tracker=replace(base.tracker, adapt_rate=rate))
        tracker = MarkerTracker(config, rec.camera)
        detected[rate] = np.array([[o.tracked for o in tracker.update(f)] for f in rec])
    # Gain 1 + 0.3 sin(2 pi t / T) falls to 0.7 near frame 34: fixed thresholds lose the markers.
    dark = slice(30, 40)
    visible = truth.marker_n_px[dark] >= 15
    assert detected[0.5][dark][visible].mean() > 0.95
    assert detected[0.0][dark][visible].mean() < 0.5


def test_a_shaded_marker_is_centred_on_its_whole_disc(tmp_path):
    """Under a directional light with 30 % ambient a marker's pixels run from V 255 on its lit side to a third of
    that on its shaded side. Ranges re-centred on the blob's mean cut one side off (the top of V, here the lit
    side): the right wrist's blob centroid sat up to 1.4 px off its centre, 2 mm across the ray at 1.4 m. The
    adapted ranges keep the configured saturation and value inside them."""
    from tests.conftest import make_recording
    from twistcap.calib.camera import project

    path = make_recording(tmp_path, "shaded", frames=30, **{"lighting.ambient": 0.3})
    rec, truth = open_recording(path), SynthTruth(path)
    tracker = MarkerTracker(load_session_config(path / "markers.toml"), rec.camera)
    for frame in rec:
        for o in tracker.update(frame):
            j = truth.marker_names.index(o.name)
            if truth.marker_n_px[frame.index, j] >= 15:  # whole in view
                centre = project(truth.marker_centres[frame.index, j][None], rec.camera)[0]
                assert np.linalg.norm(o.pixel - centre) < 0.4, (o.name, frame.index)  # measured: 0.27 at most


def test_shared_colours_without_hints_need_matching_blob_count(crossing_recording, tmp_path):
    data = load_toml(crossing_recording / "markers.toml")
    for marker in data["marker"]:
        del marker["initial_px"]
    cfg_path = tmp_path / "m.toml"
    cfg_path.write_text(to_toml(data))
    config = load_session_config(cfg_path)
    rec = open_recording(crossing_recording)
    # Left-to-right rule: works when each colour shows exactly one blob per arm.
    tracker = MarkerTracker(config, rec.camera)
    obs = tracker.update(rec.read(0))
    truth = SynthTruth(crossing_recording)
    for k, o in enumerate(obs):
        assert np.linalg.norm(o.position - truth.marker_centres[0, k]) < 0.005
    # A third yellow blob (a stray sticker) makes the rule ambiguous: a clear error.
    frame = rec.read(0)
    color = frame.color.copy()
    color[5:25, 5:25] = frame.color[int(obs[2].pixel[1]), int(obs[2].pixel[0])]
    from twistcap import Frame

    with pytest.raises(InputError, match="share a colour: expected 2 blobs in the first frame, found 3"):
        MarkerTracker(config, rec.camera).update(Frame(0, 0.0, color, frame.points))


def test_marker_never_seen_warns_and_stays_lost(marker_recording, tmp_path):
    text = (marker_recording / "markers.toml").read_text()
    text += '\n[[marker]]\nname = "PURPLE"\nhsv_low = [135, 250, 250]\nhsv_high = [136, 255, 255]\n'
    (tmp_path / "m.toml").write_text(text)
    config = load_session_config(tmp_path / "m.toml")
    rec = open_recording(marker_recording)
    tracker = MarkerTracker(config, rec.camera)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        obs = tracker.update(rec.read(0))
    assert any(issubclass(w.category, TwistcapWarning) and "PURPLE" in str(w.message) for w in caught)
    assert obs[-1].state == "lost" and np.isnan(obs[-1].position).all()


@pytest.mark.parametrize("body, message", [
    ('[[marker]]\nname = "A"\nhsv_low = [10, 100, 50]\nhsv_high = [20, 90, 255]\n', "empty S range"),
    ('[[marker]]\nname = "A"\nhsv_low = [10, 100, 50]\nhsv_high = [200, 255, 255]\n', "hsv_high H = 200 outside"),
    ('[[marker]]\nname = "A"\nhsv_low = [10, 100, 50]\nhsv_high = [20, 255, 255]\n'
     '[[link]]\nname = "L"\nfrom = "A"\nto = "B"\n', "link L: unknown marker 'B'"),
    ('[[marker]]\nname = "A"\nhsv_low = [10, 100, 50]\nhsv_high = [20, 255, 255]\ncolour = "red"\n',
     "unknown key 'colour'"),
    ('[[marker]]\nname = "A"\nhsv_low = [10, 100]\nhsv_high = [20, 255, 255]\n', "expected a list of 3 values"),
    ('[tracker]\nmin_px = 5\n', "no \\[\\[marker\\]\\] table"),
    ('[[marker]]\nname = "A"\nhsv_low = [10, 100, 50]\nhsv_high = [20, 255, 255]\n[tracker]\nadapt_rate = 2.0\n',
     "adapt_rate"),
    # a field the table checks itself is named once, dotted
    ('[[marker]]\nname = "A"\nhsv_low = [10, 100, 50]\nhsv_high = [20, 255, 255]\n[twist]\nframe_gap = 0\n',
     "markers.toml: twist.frame_gap: must be 1"),
    ('[[marker]]\nname = "A"\nhsv_low = [10, 100, 50]\nhsv_high = [20, 255, 255]\n[twist]\naxis_distance_m = -1\n',
     "markers.toml: twist.axis_distance_m: must be positive"),
    ('[[marker]]\nname = "A"\nhsv_low = [10, 100, 50]\nhsv_high = [20, 255, 255]\n[twist]\nlimb_filter = "maybe"\n',
     "twist.limb_filter: expected one of"),
])
def test_bad_marker_config(tmp_path, body, message):
    path = tmp_path / "markers.toml"
    path.write_text(body)
    with pytest.raises(InputError, match=message) as info:
        load_session_config(path)
    assert "markers.toml" in str(info.value)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_two_way_smoother_is_stiff_when_still_and_follows_a_swing(seed):
    """A marker still for 2 s, then swung 8 cm towards the camera and back within half a second (60 fps), then
    still again, with 2 mm of depth noise. One process noise for the whole track (the likeliest) gave 1.17 mm in
    the still phases and 1.49 in the swing; each sample's own (a hidden Markov chain over the bank) 0.45 and 1.41."""
    from twistcap.markers.smoothing import smooth_depths

    t = np.arange(300)
    truth = 1.5 + np.where((t >= 120) & (t < 150), 0.08 * np.sin(2 * np.pi * (t - 120) / 30.0) ** 2, 0.0)
    z = truth + np.random.default_rng(seed).normal(0, 0.002, len(t))
    error = smooth_depths(z) - truth
    still, swing = (t < 100) | (t >= 170), (t >= 115) & (t < 155)
    assert np.sqrt(np.mean(error[still] ** 2)) < 0.0007  # measured: 0.45-0.54 mm
    assert np.sqrt(np.mean(error[swing] ** 2)) < 0.0018  # measured: 1.33-1.56 mm


def test_a_hidden_marker_keeps_the_link_going_and_is_not_written(marker_recording, tmp_path, monkeypatch):
    """A partly hidden marker whose outline cannot place its centre, with less than half of it showing, is
    "hidden": its rough position (a free sphere fit to part of a cap, 10-14 mm off on the tennis serve's hidden
    elbows against 1.9 mm for tracked ones) keeps its track and the twist link going, but markers.csv gives it no
    coordinates. Here the right elbow is made to look so in frames 30-39."""
    from twistcap.io.results import read_markers_csv, read_twist_csv
    from twistcap.markers import tracker as marker_tracker
    from twistcap.pipeline import run

    real = marker_tracker.MarkerTracker._centred
    current = {}

    def centred(self, points, b, position, radius):
        if current.get("frame") in range(30, 40) and b is current.get("elbow_blob"):
            return b, False
        return real(self, points, b, position, radius)

    real_update = marker_tracker.MarkerTracker.update

    def update(self, frame):
        current["frame"] = frame.index
        return real_update(self, frame)

    real_assign = marker_tracker.MarkerTracker._assign_group

    def assign(self, members, blobs):
        pairs = list(real_assign(self, members, blobs))
        for s, b in pairs:
            if s.spec.name == "R_ELBOW":
                current["elbow_blob"] = b
        return pairs

    monkeypatch.setattr(marker_tracker.MarkerTracker, "_centred", centred)
    monkeypatch.setattr(marker_tracker.MarkerTracker, "update", update)
    monkeypatch.setattr(marker_tracker.MarkerTracker, "_assign_group", assign)
    monkeypatch.setattr(marker_tracker, "_MIN_SHOWING", 10.0)  # every blob "shows too little"
    run(open_recording(marker_recording), load_session_config(marker_recording / "markers.toml"), tmp_path / "out")
    frames, _, names, data = read_markers_csv(tmp_path / "out" / "markers.csv")
    elbow = names.index("R_ELBOW")
    hidden = (frames >= 30) & (frames < 40)
    assert not data["tracked"][hidden, elbow].any() and data["tracked"][~hidden, elbow].all()
    assert np.isnan(data["positions"][hidden, elbow]).all()
    states = [r.split(",")[-1] for r in (tmp_path / "out" / "markers.csv").read_text().splitlines()
              if ",R_ELBOW," in r]
    assert states[30:40] == ["hidden"] * 10
    twist = read_twist_csv(tmp_path / "out" / "twist.csv")["R_FOREARM"]
    assert np.isfinite(twist["rate"][30:40]).all()  # the link's ends were still there
