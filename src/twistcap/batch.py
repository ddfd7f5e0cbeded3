"""Many recordings, one configuration: each recording is one task, on a Dask cluster or in this process.

Each recording's outputs go to ``OUT/<recording name>/`` exactly as :func:`twistcap.run` writes them (atomically,
on the worker); ``OUT/batch.csv`` lists every recording with its status and figures. A recording whose outputs
are complete for the same resolved configuration (``config_hash`` in its ``session.json``) is skipped, so a batch
that was stopped half-way and started again only runs what is missing, failed or changed.

Workers open the recordings by path: the client, the scheduler and every worker must see the recordings and
``OUT`` under the same paths (one machine, or a shared file system on a cluster). Only the paths, the
configuration and the small per-recording summaries travel through the scheduler.
"""

from __future__ import annotations

import csv
import glob
import io
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from .config import SessionConfig
from .errors import InputError, TwistcapError

#: The files a finished run leaves (session.json is written last: its presence means the others are whole).
RUN_OUTPUTS = ("markers.csv", "session.json")


@dataclass(frozen=True)
class BatchTask:
    """One recording of a batch: where it is read from and where its outputs go."""

    recording: str
    out: str
    camera: str | None = None

    @property
    def name(self) -> str:
        return Path(self.recording).name


@dataclass(frozen=True)
class BatchOutcome:
    """What became of one recording (``status``: done, skipped or failed)."""

    name: str
    recording: str
    status: str
    seconds: float = 0.0
    frames: int = 0
    frames_per_second: float = float("nan")
    ended: str = ""
    figures: dict = field(default_factory=dict)
    error: str = ""
    worker: str = ""
    started: float = 0.0
    finished: float = 0.0
    worker_rss_mb: float = float("nan")  # the worker's resident memory when the task ended


def expand_recordings(items: Iterable[str | Path]) -> list[Path]:
    """Recording folders from the command line: folders, globs (quoted, so that the shell leaves them), and
    ``@list.txt`` or ``list.txt`` files of one path per line (``#`` starts a comment)."""
    paths: list[Path] = []
    for item in items:
        text = str(item)
        if text.startswith("@") or (text.endswith(".txt") and Path(text).is_file()):
            listing = Path(text.lstrip("@"))
            try:
                lines = listing.read_text(encoding="utf-8").splitlines()
            except (OSError, UnicodeDecodeError) as exc:
                raise InputError(f"{listing}: cannot read the list of recordings ({exc.__class__.__name__})") from None
            base = listing.parent
            for line in lines:
                line = line.split("#", 1)[0].strip()
                if line:
                    p = Path(line)
                    paths.append(p if p.is_absolute() else base / p)
        elif glob.has_magic(text):
            found = sorted(Path(p) for p in glob.glob(text) if Path(p).is_dir())
            if not found:
                raise InputError(f"{text}: the pattern matches no recording folder")
            paths.extend(found)
        else:
            paths.append(Path(text))
    if not paths:
        raise InputError("batch: no recordings given")
    names: dict[str, Path] = {}
    for p in paths:
        if p.name in names and names[p.name].resolve() != p.resolve():
            raise InputError(f"{p}: has the same folder name as {names[p.name]} (outputs go to OUT/<name>/)")
        names[p.name] = p
    return list(dict.fromkeys(paths))


def completed(out: str | Path, config_hash: str) -> dict | None:
    """The session.json of a finished run in ``out`` made with the configuration ``config_hash``, else None."""
    out = Path(out)
    session = _load_json(out / "session.json")
    if session is None or session.get("config_hash") != config_hash or session.get("ended") != "complete":
        return None
    if not all((out / name).is_file() for name in RUN_OUTPUTS):
        return None
    return session


def _load_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def summary_figures(session: dict, evaluation: dict | None = None) -> dict:
    """The figures batch.csv shows for one finished recording: twist and marker quality from its session.json,
    and the scores of its eval.json where there is truth."""
    figures: dict = {}
    quality = session.get("quality", {})
    tracked = [m.get("tracked_fraction", float("nan")) for m in quality.get("markers", {}).values()]
    if tracked:
        figures["markers_tracked_min"] = min(tracked)
    for link, q in quality.get("twist", {}).items():
        figures[f"{link}.estimated_fraction"] = q.get("estimated_fraction")
    if not evaluation:
        return figures
    rmse = [m.get("rmse_mm") for m in evaluation.get("markers", {}).values() if m.get("rmse_mm") is not None]
    if rmse:
        figures["marker_rmse_mm_max"] = max(rmse)
    for link, t in evaluation.get("twist", {}).items():
        for key in ("gain", "rate_rmse_deg", "direction_accuracy", "window_error_median_deg"):
            figures[f"{link}.{key}"] = t.get(key)
    return figures


def run_task(task: BatchTask, config: SessionConfig) -> BatchOutcome:
    """Run one recording into ``task.out`` (what a worker does). A bad recording becomes a failed outcome with
    its error line; it never raises, so one recording cannot stop the others."""
    import socket

    started = time.time()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    try:
        from .io.open import open_recording
        from .pipeline import run

        recording = open_recording(task.recording, camera=task.camera, stereo=config.stereo)
        result = run(recording, config, task.out, twist=bool(config.twist_links))
        evaluation = None
        if (Path(task.recording) / "truth" / "scene.npz").exists():
            from .evaluation import evaluate
            from .io.results import write_session

            evaluation = evaluate(task.out, task.recording)
            write_session(Path(task.out) / "eval.json", evaluation)
        session = result.session
        return BatchOutcome(task.name, task.recording, "done", time.time() - started, session["frames_processed"],
                            session["timing"]["frames_per_second"], session["ended"],
                            summary_figures(session, evaluation),
                            worker=worker, started=started, finished=time.time(), worker_rss_mb=_rss_mb())
    except TwistcapError as exc:
        error = str(exc)
    except MemoryError:
        error = "out of memory"
    except Exception as exc:  # a bug, reported in the recording's row instead of ending the batch
        error = f"internal error: {type(exc).__name__}: {exc}"
    return BatchOutcome(task.name, task.recording, "failed", time.time() - started, error=error, worker=worker,
                        started=started, finished=time.time())


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


@dataclass(frozen=True)
class BatchReport:
    outcomes: tuple[BatchOutcome, ...]
    csv_path: Path
    seconds: float
    dashboard: str | None = None

    @property
    def failed(self) -> list[BatchOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)


Callback = Callable[[BatchOutcome], None]


def run_batch(recordings: Iterable[str | Path], config: SessionConfig, out: str | Path, *, workers: int = 2,
              scheduler: str | None = None, connect_timeout_s: float = 10.0, in_process: bool = False,
              force: bool = False, camera: str | None = None,
              on_start: Callable[[int, int, str | None], None] | None = None,
              on_outcome: Callback | None = None) -> BatchReport:
    """Run every recording into ``out/<name>/`` and write ``out/batch.csv``.

    Parameters
    ----------
    workers
        Worker processes of the local Dask cluster (one thread each; a recording's decoding has a thread of its own).
    scheduler
        Address of a running Dask scheduler (``tcp://host:8786``) instead of a local cluster.
    connect_timeout_s
        How long to keep trying to reach ``scheduler`` before giving up with an error.
    in_process
        Run the recordings here, one after another (also what happens when Dask is not installed).
    force
        Run every recording, even those whose outputs are complete for this configuration.
    on_start, on_outcome
        Called with (to run, skipped, dashboard address) once the plan is made, and with each outcome.
    """
    from .pipeline import config_hash

    t0 = time.perf_counter()
    out = Path(out)
    paths = expand_recordings(recordings)
    out.mkdir(parents=True, exist_ok=True)
    digest = config_hash(config)
    outcomes: dict[str, BatchOutcome] = {}
    todo: list[BatchTask] = []
    for path in paths:
        task = BatchTask(str(path.resolve()), str((out / path.name).resolve()), camera)
        session = None if force else completed(task.out, digest)
        if session is not None:
            outcomes[task.name] = BatchOutcome(task.name, task.recording, "skipped", 0.0, session["frames_processed"],
                                               session["timing"]["frames_per_second"], session["ended"],
                                               summary_figures(session, _load_json(Path(task.out) / "eval.json")))
        else:
            todo.append(task)
    dashboard = None

    def record(outcome: BatchOutcome) -> None:
        outcomes[outcome.name] = outcome
        if on_outcome:
            on_outcome(outcome)

    try:
        if todo and not in_process and _installed("distributed"):
            dashboard = _run_on_dask(todo, config, workers, scheduler, connect_timeout_s, record,
                                     lambda d: on_start and on_start(len(todo), len(paths) - len(todo), d))
        else:
            if scheduler is not None and not _installed("distributed"):
                raise InputError("--scheduler needs Dask: pip install 'twistcap[batch]'")
            if on_start:
                on_start(len(todo), len(paths) - len(todo), None)
            for task in todo:
                record(run_task(task, config))
    finally:  # the rows of everything that finished, even when the batch itself was stopped
        ordered = tuple(outcomes[p.name] for p in paths if p.name in outcomes)
        csv_path = write_batch_csv(out / "batch.csv", ordered)
    return BatchReport(ordered, csv_path, time.perf_counter() - t0, dashboard)


def _installed(module: str) -> bool:
    from importlib.util import find_spec

    return find_spec(module) is not None


def _run_on_dask(todo: list[BatchTask], config: SessionConfig, workers: int, scheduler: str | None,
                 connect_timeout_s: float, record: Callback, started: Callable[[str | None], None]) -> str | None:
    import logging

    from distributed import Client, LocalCluster

    if workers < 1:
        raise InputError(f"workers: must be at least 1, got {workers}")
    if not connect_timeout_s > 0:
        raise InputError(f"connect timeout: must be positive, got {connect_timeout_s}")
    cluster = None
    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=f"{connect_timeout_s}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"scheduler {scheduler}: cannot connect ({exc.__class__.__name__}: {exc})") from None
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=":0" if _installed("bokeh") else None, silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        return _submit_all(client, todo, config, record, started, remote=scheduler is not None)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _submit_all(client, todo: list[BatchTask], config: SessionConfig, record: Callback,
                started: Callable[[str | None], None], *, remote: bool) -> str | None:
    from distributed import as_completed

    dashboard = client.dashboard_link if (remote or _installed("bokeh")) else None
    started(dashboard)
    # Each recording is its own task; pure=False so that a re-run after a change on disk is not cached.
    futures = [client.submit(run_task, task, config, key=f"twistcap-{i}-{task.name}", pure=False)
               for i, task in enumerate(todo)]
    by_key = {f.key: t for f, t in zip(futures, todo)}
    try:
        for future in as_completed(futures):
            try:
                record(future.result())
            except Exception as exc:  # the worker died (killed, out of memory): the recording failed
                task = by_key[future.key]
                record(BatchOutcome(task.name, task.recording, "failed",
                                    error=f"worker lost: {type(exc).__name__}: {exc}"))
    finally:
        for f in futures:
            f.cancel()
    return dashboard


BASE_COLUMNS = ("recording", "status", "frames", "frames_per_second", "seconds", "ended", "path", "error")


def write_batch_csv(path: Path, outcomes: Iterable[BatchOutcome]) -> Path:
    """batch.csv: one row per recording, its figures as further columns (written whole or not at all)."""
    outcomes = list(outcomes)
    extra = list(dict.fromkeys(k for o in outcomes for k in o.figures))
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(list(BASE_COLUMNS) + extra)
    for o in outcomes:
        fps = "" if o.frames_per_second != o.frames_per_second else o.frames_per_second
        row = [o.name, o.status, o.frames, fps, round(o.seconds, 2), o.ended, o.recording, o.error]
        row += [_cell(o.figures.get(k)) for k in extra]
        writer.writerow(row)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buffer.getvalue(), encoding="utf-8")
    os.replace(tmp, path)
    return path


def _cell(value) -> str:
    if value is None or (isinstance(value, float) and value != value):
        return ""
    return f"{value:.4g}" if isinstance(value, float) else str(value)


__all__ = ["BatchOutcome", "BatchReport", "BatchTask", "completed", "expand_recordings", "run_batch", "run_task",
           "summary_figures", "write_batch_csv"]
