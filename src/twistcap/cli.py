"""Command line: ``twistcap <command> ...``. Each command parses its arguments, builds a config and calls
one library function. Any :class:`TwistcapError` becomes one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import functools
import json
import sys
import warnings
from pathlib import Path


from . import __version__
from .errors import InputError, TwistcapError

EXIT_INPUT = 2


def _formatter(prog: str) -> argparse.HelpFormatter:
    return argparse.RawDescriptionHelpFormatter(prog, max_help_position=32)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line + usage, exit 2 (argparse's default, made explicit)
        self.print_usage(sys.stderr)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(EXIT_INPUT)


def _command(sub, name: str, help_text: str, example: str) -> argparse.ArgumentParser:
    return sub.add_parser(name, help=help_text, description=help_text, epilog=f"example:\n  {example}",
                          formatter_class=_formatter)


# --- info --------------------------------------------------------------------------------------------
def _add_recording_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="recording folder (twistcap, TUM or stereo layout)")
    p.add_argument("--camera", choices=["tum-fr1", "tum-fr2", "tum-fr3"],
                   help="TUM intrinsics preset when the folder has no camera.json")
    p.add_argument("--strict", action="store_true", help="treat gaps in frame numbering as errors")
    p.add_argument("--max-dt-ms", type=float, default=20.0,
                   help="TUM: colour/depth association window in milliseconds (default 20)")


def _add_config_and_out(p: argparse.ArgumentParser, config_help: str = "marker and link configuration (TOML)",
                        out_help: str = "output folder") -> None:
    p.add_argument("--config", type=Path, required=True, help=config_help)
    p.add_argument("--out", type=Path, required=True, help=out_help)


def _open(args, stereo=None):
    """Open the recording named on the command line (stereo: disparity settings from the config's [stereo])."""
    from .io.open import open_recording

    return open_recording(args.recording, camera=args.camera, strict=args.strict, stereo=stereo,
                          max_dt_s=args.max_dt_ms / 1000.0)


def cmd_info(args) -> int:
    from .io.summary import format_summary, summarize_recording

    info = summarize_recording(_open(args), max_frames=args.sample)
    print(json.dumps(info, indent=2) if args.json else format_summary(info))
    return 0


# --- synth -------------------------------------------------------------------------------------------
def _parse_hide(text: str) -> dict:
    try:
        name, start, stop = text.split(":")
        return {"marker": name, "start": int(start), "stop": int(stop)}
    except ValueError:
        raise InputError(f"--hide: expected NAME:START:STOP, got {text!r}") from None


def cmd_synth(args) -> int:
    from ._progress import Progress
    from .synth.config import load_synth_config
    from .synth import synthesize

    overrides = {"frames": args.frames, "fps": args.fps, "seed": args.seed, "motion": args.motion,
                 "motion_file": str(args.motion_file) if args.motion_file else None,
                 "c3d_start_s": args.c3d_start, "marker_palette": args.palette, "sleeve": args.sleeve,
                 "sensor.depth_noise_k": args.noise_k,
                 "sensor.depth_noise_correlation_px": args.noise_correlation, "sensor.gain_amplitude": args.gain,
                 "stereo": True if args.stereo else None, "baseline_m": args.baseline,
                 "parametric.twist_amplitude_deg": args.twist_amplitude, "parametric.twist_hz": args.twist_hz}
    if args.motion_file and not args.motion:
        overrides["motion"] = "c3d" if args.motion_file.suffix.lower() == ".c3d" else "csv"
    if args.hide:
        overrides["hide"] = [_parse_hide(h) for h in args.hide]
    config = load_synth_config(args.config, **overrides)
    progress = Progress("rendering", config.frames)
    summary = synthesize(args.out, config, overwrite=args.overwrite, progress=progress)
    progress.close()
    print(f"wrote {summary['frames']} frames to {args.out} ({summary['total_fps']:.1f} frames/s, "
          f"rendering alone {summary['render_fps']:.1f} frames/s); ground truth in {Path(args.out) / 'truth'}")
    return 0


# --- track / pick-colors -----------------------------------------------------------------------------
def _load_session(args):
    from .config import load_session_config

    return load_session_config(args.config)


def cmd_track(args) -> int:
    from ._progress import Progress
    from ._stop import stop_on_signals
    from .pipeline import track

    config = _load_session(args)
    recording = _open(args, config.stereo)
    progress = Progress("tracking", len(recording))
    with stop_on_signals() as stop:
        result = track(recording, config, args.out, baseline=args.baseline, progress=progress, stop=stop)
    progress.close()
    session = result.session
    quality = session["quality"]["markers"]
    worst = min(quality.items(), key=lambda kv: kv[1]["tracked_fraction"])
    print(f"tracked {session['frames_processed']} frames at {session['timing']['frames_per_second']} frames/s; "
          f"lowest detection: {worst[0]} {100 * worst[1]['tracked_fraction']:.1f} %; wrote {args.out}/markers.csv"
          + _ended_note(session))
    return 0


def _ended_note(session: dict) -> str:
    return "" if session.get("ended") == "complete" else \
        f" (stopped early: {session['frames_processed']} of {session['recording']['frames']} frames kept)"


def cmd_pick_colors(args) -> int:
    from .io.atomic import atomic_file
    from .io.images import read_color
    from .markers.pick import find_color_blobs, propose_markers, starter_config

    if args.recording.is_file() and args.recording.suffix.lower() not in (".bag", ".db3"):  # one image
        color, source = read_color(args.recording), str(args.recording)
    else:
        recording = _open(args)
        if not 0 <= args.frame < len(recording):
            raise InputError(f"--frame {args.frame}: recording has frames 0..{len(recording) - 1}")
        color, source = recording.read(args.frame).color, f"{args.recording} frame {args.frame}"
    entries = propose_markers(find_color_blobs(color, min_saturation=args.min_saturation))
    if not entries:
        raise InputError(f"{source}: no saturated blobs found (try --min-saturation lower than {args.min_saturation})")
    text = starter_config(entries, source)
    if args.out:
        with atomic_file(args.out) as handle:
            handle.write(text)
        print(f"wrote {len(entries)} markers to {args.out}")
    else:
        print(text, end="")
    return 0


# --- run / eval / demo / batch / export / report ----------------------------------------------------
def cmd_run(args) -> int:
    from ._progress import Progress
    from ._stop import stop_on_signals
    from .config import load_session_config
    from .pipeline import run

    config = load_session_config(args.config, **{"twist.method": args.twist_method, "twist.frame_gap": args.frame_gap})
    if not config.twist_links:
        raise InputError(f"{args.config}: no [[link]] with twist = true; nothing to measure (use 'twistcap track')")
    recording = _open(args, config.stereo)
    progress = Progress("running", len(recording))
    with stop_on_signals() as stop:
        result = run(recording, config, args.out, progress=progress, stop=stop, save_flows=not args.no_flows)
    progress.close()
    session = result.session
    extras = []
    if args.overlay:
        from .report import write_overlay

        extras.append(write_overlay(args.out, recording=recording).name)
    if not args.no_report:  # written once, at the end: no per-frame cost
        from .report import write_report

        extras.append(write_report(args.out).name)
    tw = session["quality"]["twist"]
    parts = ", ".join(f"{k}: twist estimated in {100 * v['estimated_fraction']:.0f} % of frames" for k, v in tw.items())
    print(f"processed {session['frames_processed']} frames at {session['timing']['frames_per_second']} frames/s "
          f"({config.twist.method}); {parts}; results in {args.out}/ (markers.csv, twist.csv, palm.csv, session.json"
          + "".join(f", {e}" for e in (["flows.npz"] if not args.no_flows else []) + extras) + ")" + _ended_note(session))
    return 0


def cmd_eval(args) -> int:
    from .evaluation import evaluate, format_evaluation
    from .io.results import write_session

    result = evaluate(args.out, args.truth)
    print(format_evaluation(result))
    write_session(args.out / "eval.json", result)
    return 0


def cmd_calibrate_stereo(args) -> int:
    import glob

    from .calib.stereo import calibrate_stereo, parse_board, write_stereo_yaml

    left, right = sorted(glob.glob(args.left)), sorted(glob.glob(args.right))
    if not left or not right:
        raise InputError(f"--left {args.left!r} and --right {args.right!r}: one of them matched no images")
    calib = calibrate_stereo(left, right, parse_board(args.board), args.square, max_view_error_px=args.max_view_error,
                             log=lambda m: print(m, file=sys.stderr))
    write_stereo_yaml(args.out, calib)
    print(f"calibrated from {len(calib.views)} pairs ({len(calib.rejected)} rejected: "
          f"{', '.join(calib.rejected) or 'none'}): RMS reprojection error {calib.rms:.3f} px, median epipolar error "
          f"of the rectified corners {calib.epipolar_median_px:.3f} px, baseline {calib.baseline_m:.4f} m; "
          f"wrote {args.out}")
    return 0


def cmd_demo(args) -> int:
    """Render a built-in example, run the whole pipeline on it and score it against its ground truth."""
    from ._progress import Progress
    from .demo import run_demo
    from .evaluation import format_evaluation

    if (args.out / "recording").exists() and not args.overwrite:
        print(f"using the recording already in {args.out / 'recording'} (--overwrite renders it again)")
    render, running = Progress("rendering the example", args.frames), Progress("running twistcap", args.frames)
    demo = run_demo(args.out, frames=args.frames, overwrite=args.overwrite, render_progress=render,
                    run_progress=running)
    render.close()
    running.close()
    session = demo.run.session
    print(f"twistcap demo: {session['frames_processed']} frames of a synthetic subject (both forearms twisting, "
          f"R_WRIST hidden in frames 40-49) at {session['timing']['frames_per_second']} frames/s")
    print(format_evaluation(demo.evaluation))
    print(f"\nresults: {demo.results}/ (markers.csv, twist.csv, palm.csv, flows.npz, session.json, eval.json"
          + (f", {demo.report.name}" if demo.report else "") + f"); the recording and its ground truth: "
          f"{demo.recording}/")
    return 0


def cmd_batch(args) -> int:
    """Every recording into OUT/<recording name>/ (on Dask when installed); one failure does not stop the others."""
    from ._progress import Progress
    from ._stop import sigterm_as_interrupt
    from .batch import run_batch
    from .config import load_session_config

    config = load_session_config(args.config, **{"twist.method": args.twist_method})
    bar = None
    counts = {"done": 0, "failed": 0, "skipped": 0}

    def started(todo: int, skipped: int, dashboard: str | None) -> None:
        nonlocal bar
        counts["skipped"] = skipped
        where = f"; Dask dashboard: {dashboard}" if dashboard else ""
        print(f"{todo} recordings to run, {skipped} already complete for this configuration{where}", file=sys.stderr)
        bar = Progress("recordings", todo, unit="rec").bar

    def finished(outcome) -> None:
        counts[outcome.status] += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(done=counts["done"], failed=counts["failed"],
                            running=max(0, bar.total - bar.n))
        if outcome.status == "failed":
            (bar.write if bar is not None else print)(f"{outcome.name}: failed: {outcome.error}")

    with sigterm_as_interrupt():
        report = run_batch(args.recordings, config, args.out, workers=args.workers, scheduler=args.scheduler,
                           connect_timeout_s=args.connect_timeout, in_process=args.in_process, force=args.force,
                           camera=args.camera, on_start=started, on_outcome=finished)
    if bar is not None:
        bar.close()
    print(f"{report.count('done')} run, {report.count('skipped')} skipped (complete), {report.count('failed')} "
          f"failed in {report.seconds:.1f} s; per recording: {report.csv_path}")
    if report.failed:
        sys.stderr.write(f"twistcap: error: {len(report.failed)} of {len(report.outcomes)} recordings failed "
                         f"(see {report.csv_path})\n")
        return EXIT_INPUT
    return 0


def cmd_live(args) -> int:
    """Capture from a camera or a replayed recording in real time."""
    from ._stop import stop_on_signals
    from .config import load_session_config
    from .live import capture, open_source

    config = load_session_config(args.config)
    if args.record is not None and args.record.exists():
        raise InputError(f"{args.record}: exists already (not overwritten)")
    if args.out.exists() and (args.out / "session.json").exists():
        raise InputError(f"{args.out}: holds a finished session already (not overwritten)")
    width, height = _size(args.size)
    source = open_source(args.source, stereo_calib=args.stereo_calib, side_by_side=args.side_by_side, width=width,
                         height=height, fps=args.fps, record=args.record if args.source.startswith("realsense")
                         else None, stereo_config=config.stereo, speed=args.speed,
                         preload=False if args.no_preload else None)
    if getattr(source, "preload", False):
        print(f"replay: decoding its {len(source.recording)} frames into memory before the clock starts "
              f"(--no-preload: while they play)", file=sys.stderr)
    print(f"capturing from {args.source} ({source.camera.width}x{source.camera.height} at {source.fps:g} fps); "
          f"Ctrl-C stops", file=sys.stderr)
    with stop_on_signals() as stop:
        result = capture(source, config, args.out, duration_s=args.duration, record=args.record,
                         stereo_yaml=args.stereo_calib, preview=args.preview, stop=stop)
    live = result.session["live"]
    lat = live["latency_ms"]
    print(f"{live['ended']}: {live['frames_captured']} frames captured, {live['frames_processed']} processed, "
          f"{live['frames_dropped']} dropped ({100 * live['dropped_fraction']:.1f} %), {live['achieved_fps']} frames/s, "
          f"latency median {lat.get('median', float('nan'))} ms; results in {args.out}/"
          + (f"; recording in {result.recording}" if result.recording else ""))
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    if w <= 0 or h <= 0:
        raise InputError(f"--size {text!r}: width and height must be positive")
    return w, h


def cmd_export(args) -> int:
    from .export.session import export_results

    summary = export_results(args.results, args.format, args.out, fill_gaps=args.fill_gaps, lowpass_hz=args.lowpass)
    print(summary.describe())
    return 0


def cmd_report(args) -> int:
    from .report import write_report

    out = write_report(args.results, truth=args.truth)
    print(f"wrote {out}")
    return 0


def cmd_overlay(args) -> int:
    from ._progress import Progress
    from .report import write_overlay

    progress = Progress("drawing", 0)
    out = write_overlay(args.results, out=args.out, encoder=args.encoder, progress=progress)
    progress.close()
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="twistcap", formatter_class=_formatter,
                     description="Motion capture from one RGB-D or stereo camera: colour markers, joint "
                                 "positions and forearm twist from 3D surface flow.",
                     epilog="examples:\n  twistcap demo demo_out\n  twistcap synth rec --frames 90\n"
                            "  twistcap run rec --config rec/markers.toml --out results\n\n"
                            "Run 'twistcap COMMAND --help' for the options of one command.")
    parser.add_argument("--version", action="version", version=f"twistcap {__version__}")
    parser.add_argument("--debug", action="store_true", help="show Python tracebacks for internal errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = _command(sub, "info", "Describe a recording: frames, size, fps, depth range, invalid depth.",
                 "twistcap info rec/   (or: twistcap info tum_folder --camera tum-fr2)")
    _add_recording_options(p)
    p.add_argument("--sample", type=int, default=30, help="frames decoded for depth statistics (0 = all)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_info)

    p = _command(sub, "synth", "Render a synthetic RGB-D (or stereo) recording of a person's arms, with ground "
                               "truth.", "twistcap synth rec --frames 90 --hide R_WRIST:40:50")
    p.add_argument("out", type=Path, help="output recording folder (must not exist, or use --overwrite)")
    p.add_argument("--config", type=Path, help="synth TOML file (see docs/synth.md); flags override it")
    p.add_argument("--frames", type=int)
    p.add_argument("--fps", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--motion", choices=["parametric", "crossing", "csv", "c3d"],
                   help="parametric arm swing, arms crossing in front of the body, or a file")
    p.add_argument("--motion-file", type=Path, help="CSV of joint centres and twist, or a C3D mocap file")
    p.add_argument("--c3d-start", type=float, help="seconds into the C3D file to start from")
    p.add_argument("--palette", choices=["distinct", "shared"], help="six colours, or the same three on both arms")
    p.add_argument("--sleeve", choices=["textured", "plain"])
    p.add_argument("--noise-k", type=float, help="depth noise sigma_z = k z^2 (default 0.0015)")
    p.add_argument("--noise-correlation", type=float, metavar="PX",
                   help="correlate the depth noise over a Gaussian of PX pixels, as window-matching sensors do "
                        "(sigma_z unchanged; default 0: independent per pixel)")
    p.add_argument("--gain", type=float, help="lighting gain amplitude (default 0.3 = +-30%%)")
    p.add_argument("--twist-amplitude", type=float, help="parametric twist amplitude, degrees")
    p.add_argument("--twist-hz", type=float, help="parametric twist frequency, Hz")
    p.add_argument("--hide", action="append", metavar="NAME:START:STOP", help="hide a marker for frames START..STOP-1")
    p.add_argument("--stereo", action="store_true", help="render a stereo pair instead of RGB-D")
    p.add_argument("--baseline", type=float, help="stereo baseline in metres (default 0.12)")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_synth)

    p = _command(sub, "track", "Track the colour markers of a recording; write markers.csv and session.json.",
                 "twistcap track rec --config rec/markers.toml --out results")
    _add_recording_options(p)
    _add_config_and_out(p, "marker configuration (TOML)")
    p.add_argument("--baseline", action="store_true", help="full-frame detection without prediction (for comparison)")
    p.set_defaults(func=cmd_track)

    p = _command(sub, "pick-colors", "Propose HSV ranges for the saturated blobs of one frame (starter config).",
                 "twistcap pick-colors rec --frame 0 --out markers.toml")
    _add_recording_options(p)
    p.add_argument("--frame", type=int, default=0, help="frame position to analyse (default 0)")
    p.add_argument("--min-saturation", type=int, default=110, help="saturation a marker pixel must reach (0-255)")
    p.add_argument("--out", type=Path, help="write the TOML here instead of printing it")
    p.set_defaults(func=cmd_pick_colors)

    p = _command(sub, "run", "Markers, invisible-marker flow and twist in one pass: markers.csv, twist.csv, palm.csv.",
                 "twistcap run rec --config rec/markers.toml --out results --twist-method fit")
    _add_recording_options(p)
    _add_config_and_out(p)
    p.add_argument("--twist-method", choices=["fit", "vote"], help="measured angle (default) or the paper's vote")
    p.add_argument("--frame-gap", type=int, help="match frame t also against t-k (k > 1) and average, in place of keyframes")
    p.add_argument("--no-flows", action="store_true", help="do not keep the flows (flows.npz, for the 3D view)")
    p.add_argument("--no-report", action="store_true", help="do not write report.html at the end")
    p.add_argument("--overlay", action="store_true", help="also write overlay.mp4 (the frames with the results drawn)")
    p.set_defaults(func=cmd_run)

    p = _command(sub, "eval", "Score a run against the ground truth of a synthetic recording.",
                 "twistcap eval results --truth rec")
    p.add_argument("out", type=Path, help="output folder of 'twistcap run' or 'twistcap track'")
    p.add_argument("--truth", type=Path, required=True, help="the synthetic recording (with its truth/ folder)")
    p.set_defaults(func=cmd_eval)

    p = _command(sub, "batch", "Run (or, without twist links, track) many recordings with one configuration, on a "
                               "Dask cluster (local by default); resumable.",
                 "twistcap batch 'study/*/' --config markers.toml --out results --workers 2")
    p.add_argument("recordings", nargs="+",
                   help="recording folders, quoted globs, or a text file of paths (one per line; @list.txt)")
    _add_config_and_out(p, out_help="one sub-folder per recording is written here, and batch.csv")
    p.add_argument("--camera", choices=["tum-fr1", "tum-fr2", "tum-fr3"], help="TUM intrinsics preset")
    p.add_argument("--twist-method", choices=["fit", "vote"])
    p.add_argument("--workers", type=int, default=2, help="worker processes of the local Dask cluster (default 2)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to keep trying to reach --scheduler (default 10)")
    p.add_argument("--in-process", action="store_true", help="no Dask: one recording after another in this process")
    p.add_argument("--force", action="store_true", help="run every recording, even those already complete")
    p.set_defaults(func=cmd_batch)

    p = _command(sub, "live", "Capture in real time from a RealSense, OpenCV stereo cameras or a replayed "
                              "recording; rows are written as frames are processed.",
                 "twistcap live realsense --config markers.toml --out session1 --duration 60 --record s1.db3")
    p.add_argument("source", help="realsense[:SERIAL], opencv:I,J (or opencv:I --side-by-side), or replay:PATH")
    _add_config_and_out(p)
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--record", type=Path, help="also record what is captured (RealSense: a .db3 file of rs.recorder; "
                                              "otherwise a recording folder)")
    p.add_argument("--preview", action="store_true", help="show the frames with the results drawn (needs a display)")
    p.add_argument("--stereo-calib", type=Path, help="OpenCV stereo cameras: stereo.yaml from calibrate-stereo")
    p.add_argument("--side-by-side", action="store_true", help="one OpenCV device delivering both views in one image")
    p.add_argument("--size", default="640x480", help="RealSense stream size WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--fps", type=int, default=30, help="RealSense frame rate (default 30)")
    p.add_argument("--speed", type=float, default=1.0, help="replay: speed relative to real time (default 1)")
    p.add_argument("--no-preload", action="store_true", help="replay: decode the frames while they play, not into "
                                                          "memory before the clock starts (RGB-D up to 2 GiB)")
    p.set_defaults(func=cmd_live)

    p = _command(sub, "export", "Export markers.csv as C3D, OpenSim TRC or a wide CSV, or the arms as a BVH "
                                "skeleton turned by the measured twist, or an OpenSim .mot of elbow flexion and pronation/"
                                "supination; optional gap filling and low-pass filtering.", "twistcap export results --format trc --fill-gaps 10 "
                                                           "--lowpass 6")
    p.add_argument("results", type=Path, help="output folder of 'twistcap run' or 'twistcap track'")
    p.add_argument("--format", choices=["c3d", "trc", "csv", "bvh", "mot"], required=True)
    p.add_argument("--fill-gaps", type=int, default=0, help="fill gaps of up to N frames (cubic spline)")
    p.add_argument("--lowpass", type=float, default=0.0, help="zero-lag Butterworth cut-off in Hz (0: none)")
    p.add_argument("--out", type=Path, help="output file (default results/markers.c3d, .trc, markers_wide.csv, skeleton.bvh or "
                                                  "angles.mot)")
    p.set_defaults(func=cmd_export)

    p = _command(sub, "report", "Plots of a session and an HTML page (report.html in the results folder).",
                 "twistcap report results --truth rec")
    p.add_argument("results", type=Path)
    p.add_argument("--truth", type=Path, help="a synthetic recording: draw its ground truth too")
    p.set_defaults(func=cmd_report)

    p = _command(sub, "overlay", "Draw the results on the recording's frames: overlay.mp4 in the results folder.",
                 "twistcap overlay results")
    p.add_argument("results", type=Path, help="output folder of 'twistcap run'")
    p.add_argument("--out", type=Path, help="video file (default results/overlay.mp4)")
    p.add_argument("--encoder", choices=["auto", "ffmpeg", "opencv", "png"], default="auto",
                   help="H.264 through imageio-ffmpeg, MPEG-4 through OpenCV, or a PNG sequence (default: the "
                        "first available)")
    p.set_defaults(func=cmd_overlay)

    p = _command(sub, "demo", "Render a built-in example, run the whole pipeline on it and score it.",
                 "twistcap demo demo_out")
    p.add_argument("out", type=Path, nargs="?", default=Path("demo_out"), help="output folder (default demo_out)")
    p.add_argument("--frames", type=int, default=90)
    p.add_argument("--overwrite", action="store_true", help="render the example again even if present")
    p.set_defaults(func=cmd_demo)

    p = _command(sub, "calibrate-stereo", "Calibrate a stereo rig from chessboard pairs; write stereo.yaml (OpenCV).",
                 "twistcap calibrate-stereo --left 'L/*.jpg' --right 'R/*.jpg' --board 9x6 --square 0.025 "
                 "--out stereo.yaml")
    p.add_argument("--left", required=True, help="glob of the left images (quote it)")
    p.add_argument("--right", required=True, help="glob of the right images, same order")
    p.add_argument("--board", default="9x6", help="inner corners, COLSxROWS (default 9x6)")
    p.add_argument("--square", type=float, required=True, help="square size in metres")
    p.add_argument("--max-view-error", type=float, default=1.0, help="reject views above this RMS error (px)")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(func=cmd_calibrate_stereo)

    return parser


def _showwarning(message, category, filename, lineno, file=None, line=None) -> None:
    sys.stderr.write(f"twistcap: warning: {message}\n")


@functools.lru_cache(maxsize=1)
def _parser() -> argparse.ArgumentParser:
    """The parser, built once per process (parsing does not change it; building it takes ~10 ms)."""
    return build_parser()


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_INPUT
    warnings.showwarning = _showwarning
    try:
        if args.command in ("run", "track", "demo", "live", "batch"):
            from ._warmup import compile_if_needed

            compile_if_needed(lambda m: print(m, file=sys.stderr))
        return int(args.func(args) or 0)
    except TwistcapError as exc:
        sys.stderr.write(f"twistcap: error: {exc}\n")
        return EXIT_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("twistcap: interrupted\n")
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # a bug, not bad input: say so in one line unless --debug
        if args.debug:
            raise
        sys.stderr.write(f"twistcap: internal error: {type(exc).__name__}: {exc} (rerun with --debug for details)\n")
        return 1


if __name__ == "__main__":
    sys.exit(main())
