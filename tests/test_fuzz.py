"""No input reaches "internal error": every file a command reads is replaced by random bytes, a truncated or
empty copy, text in another encoding, or removed; the command must end with one clear line naming the file and
exit 2 (or succeed, where the damage happens to leave a valid file)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from twistcap import load_config, open_recording, run
from twistcap.cli import main

from .conftest import make_recording, once_per_session

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A 3-frame recording and a finished run of it (with its evaluation), once per session; read-only (each
    example damages a copy)."""
    def build(root: Path) -> None:
        rec = make_recording(root, "rec", frames=3)
        make_recording(root, "stereo", frames=2, stereo=True)
        run(open_recording(rec), load_config(rec / "markers.toml"), root / "out")
        assert main(["eval", str(root / "out"), "--truth", str(rec)]) == 0

    return once_per_session(tmp_path_factory, "fuzz_base", build)


def damage(kind: str, original: bytes, noise: bytes) -> bytes | None:
    """The damaged contents (None: the file is removed)."""
    if kind == "random":
        return noise
    if kind == "truncated":
        return original[: max(1, len(original) * len(noise) // 512)] if original else noise
    if kind == "empty":
        return b""
    if kind == "utf16":
        try:
            return original.decode("utf-8").encode("utf-16")
        except UnicodeDecodeError:
            return noise
    if kind == "flipped":
        data = bytearray(original)
        for i, b in enumerate(noise[:16]):
            if data:
                data[(b * 7919 + i * 104729) % len(data)] ^= 0xFF
        return bytes(data)
    return None  # "missing"


# (file under the fuzz root, the command that reads it); {rec}, {out}, {tmp} are filled in.
TARGETS = [
    ("rec/camera.json", ["info", "{rec}"]),
    ("rec/color/000001.png", ["info", "{rec}", "--sample", "0"]),
    ("rec/depth/000002.png", ["run", "{rec}", "--config", "{rec}/markers.toml", "--out", "{tmp}/o"]),
    ("rec/markers.toml", ["run", "{rec}", "--config", "{rec}/markers.toml", "--out", "{tmp}/o"]),
    ("rec/markers.toml", ["track", "{rec}", "--config", "{rec}/markers.toml", "--out", "{tmp}/o"]),
    ("rec/color/000000.png", ["pick-colors", "{rec}", "--frame", "0"]),
    ("rec/truth/scene.npz", ["eval", "{out}", "--truth", "{rec}"]),
    ("out/markers.csv", ["export", "{out}", "--format", "c3d", "--out", "{tmp}/m.c3d"]),
    ("out/twist.csv", ["export", "{out}", "--format", "mot", "--out", "{tmp}/a.mot"]),
    ("out/palm.csv", ["export", "{out}", "--format", "bvh", "--out", "{tmp}/s.bvh"]),
    ("out/session.json", ["report", "{out}"]),
    ("out/flows.npz", ["report", "{out}"]),
    ("out/eval.json", ["report", "{out}"]),
    ("out/markers.csv", ["overlay", "{out}", "--encoder", "png", "--out", "{tmp}/ov"]),
    ("rec/camera.json", ["live", "replay:{rec}", "--config", "{rec}/markers.toml", "--out", "{tmp}/o", "--speed", "4"]),
    ("rec/markers.toml", ["batch", "{rec}", "--config", "{rec}/markers.toml", "--out", "{tmp}/b", "--in-process"]),
    ("synth.toml", ["synth", "{tmp}/s", "--config", "{root}/synth.toml", "--frames", "2"]),
    ("stereo/stereo.yaml", ["info", "{root}/stereo"]),
    ("stereo/left/000001.png", ["run", "{root}/stereo", "--config", "{root}/stereo/markers.toml", "--out", "{tmp}/o"]),
    ("capture.db3", ["info", "{root}/capture.db3"]),
    ("motion.c3d", ["synth", "{tmp}/s", "--motion", "c3d", "--motion-file", "{root}/motion.c3d", "--frames", "2"]),
    ("motion.csv", ["synth", "{tmp}/s", "--motion", "csv", "--motion-file", "{root}/motion.csv", "--frames", "2"]),
]


@pytest.mark.parametrize("target, argv", TARGETS, ids=[f"{a[0]}:{t.split('/')[-1]}" for t, a in TARGETS])
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["random", "truncated", "empty", "utf16", "flipped", "missing"]),
       noise=st.binary(min_size=1, max_size=512))
def test_damaged_inputs_end_in_one_clear_line(base, capsys, target, argv, kind, noise):
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        root = tmp / "root"
        shutil.copytree(base, root)
        (root / "synth.toml").write_text("frames = 2\nseed = 3\n", encoding="utf-8")
        (root / "motion.csv").write_text("time_s,R_SHOULDER_x\n0,0.1\n", encoding="utf-8")
        path = root / target
        original = path.read_bytes() if path.exists() else b""
        data = damage(kind, original, noise)
        if data is None:
            path.unlink(missing_ok=True)
        else:
            path.write_bytes(data)
        args = [a.format(rec=root / "rec", out=root / "out", tmp=tmp, root=root) for a in argv]
        capsys.readouterr()
        code = main(args)
        err = capsys.readouterr().err
        assert "internal error" not in err, (kind, args, err)
        assert code in (0, 2), (kind, args, err)
        if code == 2:
            last = [line for line in err.splitlines() if line.startswith("twistcap: error:")]
            assert last, err


@pytest.mark.parametrize("name, argv", [
    ("markers.csv", ["export", "{out}", "--format", "c3d", "--out", "{tmp}/m.c3d"]),
    ("twist.csv", ["export", "{out}", "--format", "mot", "--out", "{tmp}/a.mot"]),
    ("palm.csv", ["export", "{out}", "--format", "bvh", "--out", "{tmp}/s.bvh"]),
])
def test_a_results_file_cut_inside_its_last_row_names_that_line(base, tmp_path, capsys, name, argv):
    """A file cut after the first field of its last row (a run killed while writing it, before atomic writes):
    the reader gave that row's other fields as None, and ezc3d then failed on a marker without a name
    ("internal error"). Found by the fuzz test above."""
    out = tmp_path / "out"
    shutil.copytree(base / "out", out)
    lines = (out / name).read_text(encoding="utf-8").splitlines(keepends=True)
    (out / name).write_text("".join(lines[:-1]) + lines[-1].split(",")[0] + "\n", encoding="utf-8")
    capsys.readouterr()
    assert main([a.format(out=out, tmp=tmp_path) for a in argv]) == 2
    assert f"{out / name}:{len(lines)}: row has missing fields" in capsys.readouterr().err


def test_a_damaged_matrix_in_stereo_yaml_is_one_line_not_an_abort(base, tmp_path):
    """Three bytes damaged in a stereo.yaml that calibrate-stereo or synth wrote (found by the fuzz test above):
    OpenCV parses the file, but ``FileNode.mat()`` on the damaged nodes corrupted the heap and aborted the whole
    process ("double free or corruption"), a pytest worker with it. Matrices are now read element by element.
    Run in a process of its own, so that an abort fails this test only."""
    import subprocess
    import sys

    rec = tmp_path / "stereo"
    shutil.copytree(base / "stereo", rec)
    data = (rec / "stereo.yaml").read_bytes()
    data = data.replace(b"sizes: [ 5 ]", b"sizes: [\xdf5 ]", 1)
    i = data.index(b"dt: d\n", data.index(b"K2:")) + 5
    data = data[:i] + b"\xf5" + data[i + 1:]
    j = data.index(b"cols", data.index(b"R2:")) + 1
    (rec / "stereo.yaml").write_bytes(data[:j] + b"\x90" + data[j + 1:])
    proc = subprocess.run([sys.executable, "-m", "twistcap.cli", "info", str(rec)], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr[-500:]
    assert proc.stderr.strip().splitlines() == [f"twistcap: error: {rec / 'stereo.yaml'}: D1 is not a matrix (needs "
                                                "integer sizes, or rows and cols, and a data list)"]
