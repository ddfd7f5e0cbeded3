"""The built-in example: a synthetic subject twisting both forearms, with its ground truth (``twistcap demo``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .results import RunResult

HIDDEN = {"marker": "R_WRIST", "start": 40, "stop": 50}


def render_example(path: str | Path, *, frames: int = 90, overwrite: bool = False, progress=None) -> Path:
    """Render the example recording into ``path`` (a twistcap-layout folder with ``markers.toml`` and
    ``truth/``): both forearms twisting while the arms move, R_WRIST hidden for ten frames from frame 40
    (when the recording is that long). Returns the folder."""
    from .synth.config import load_synth_config
    from .synth import synthesize

    hide = [HIDDEN] if frames > HIDDEN["stop"] else []
    synthesize(path, load_synth_config(None, frames=frames, hide=hide), overwrite=overwrite, progress=progress)
    return Path(path)


@dataclass(frozen=True, eq=False)
class DemoResult:
    recording: Path
    results: Path
    run: RunResult
    evaluation: dict
    report: Path | None
    rendered: bool


def run_demo(out: str | Path, *, frames: int = 90, overwrite: bool = False, render_progress=None,
             run_progress=None) -> DemoResult:
    """Render the example into ``out/recording`` (kept when already there, unless ``overwrite``), run twistcap
    on it into ``out/results``, score it against the ground truth (``eval.json``) and write the report."""
    from . import open_recording
    from .config import load_session_config
    from .evaluation import evaluate
    from .io.results import write_session
    from .pipeline import run

    out = Path(out)
    recording_dir, results_dir = out / "recording", out / "results"
    rendered = overwrite or not (recording_dir / "truth" / "scene.npz").exists()
    if rendered:
        render_example(recording_dir, frames=frames, overwrite=True, progress=render_progress)
    recording = open_recording(recording_dir)
    result = run(recording, load_session_config(recording_dir / "markers.toml"), results_dir, progress=run_progress)
    evaluation = evaluate(results_dir, recording_dir)
    write_session(results_dir / "eval.json", evaluation)
    report = None
    try:
        from .report import write_report

        report = write_report(results_dir, truth=recording_dir)
    except ImportError:  # matplotlib missing: the report is optional
        pass
    return DemoResult(recording_dir, results_dir, result, evaluation, report, rendered)
