"""Synthetic recordings rendered once per distinct configuration and kept in a cache folder.

Rendering is slower than processing (about 0.1 s a frame), and tests and benchmarks ask for the same scenes
again and again. The cache key covers the configuration overrides and the source of every module the
renderer's output depends on, so a change to either renders anew.
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import re
import shutil
import uuid
from pathlib import Path

# What a render depends on, relative to the package: the renderer, the geometry and camera model it uses,
# the image and recording writers, the configuration loader, and the C3D reader and gap filler of C3D motion
# (not this module: how renders are kept does not change them).
_SOURCES = ("synth/*.py", "geometry.py", "types.py", "_configload.py", "calib/camera.py", "io/images.py",
            "io/twistcap_layout.py", "export/formats.py", "kinematics/*.py")


def render_key(overrides: dict, package: Path | None = None) -> str:
    """A short hash of the overrides and of the renderer's source (in ``package``, twistcap's own by default).
    The source is hashed as its syntax tree, so that an edit of comments or layout alone keeps the renders."""
    package = package or Path(__file__).resolve().parents[1]
    digest = hashlib.sha1(json.dumps(overrides, sort_keys=True, default=str).encode())
    digest.update(_source_trees(package))
    return digest.hexdigest()[:12]


_SOURCE_TREES: dict[tuple, bytes] = {}  # parsing the sources takes 60 ms; a test run asks a hundred times


def _source_trees(package: Path) -> bytes:
    """The dumped syntax trees of the renderer's sources, parsed again only when a file changed."""
    paths = [path for pattern in _SOURCES for path in sorted(package.glob(pattern)) if path.name != "cache.py"]
    stamp = tuple((str(path), path.stat().st_mtime_ns, path.stat().st_size) for path in paths)
    if stamp not in _SOURCE_TREES:
        _SOURCE_TREES[stamp] = b"".join(ast.dump(ast.parse(path.read_bytes(), filename=str(path))).encode()
                                        for path in paths)
    return _SOURCE_TREES[stamp]


def cached_recording(cache: str | os.PathLike, name: str, *, one_per_name: bool = False, **overrides) -> Path:
    """The recording ``load_synth_config(None, **overrides)`` renders, from ``cache`` when it holds it.

    Safe when several processes ask at once: each renders under a name of its own and the first to finish
    publishes it with a rename. ``one_per_name``: where a name stands for one scene (the benchmarks'), a new
    render replaces the ones of the same name under other keys, which a change of the renderer left behind
    (a benchmark's renders are 20-100 MB each, and a cache that kept them all filled the disk).
    """
    from . import synthesize
    from .config import load_synth_config

    path = Path(cache) / f"{name}-{render_key(overrides)}"
    if (path / "truth" / "synth.json").exists():
        return path
    scratch = path.with_name(f"{path.name}.{uuid.uuid4().hex[:8]}")
    synthesize(scratch, load_synth_config(None, **overrides))
    try:
        os.rename(scratch, path)
    except OSError:  # another process published it first
        shutil.rmtree(scratch, ignore_errors=True)
    if one_per_name:
        stale = re.compile(re.escape(name) + r"-[0-9a-f]{12}")
        for old in Path(cache).iterdir():
            if old != path and stale.fullmatch(old.name):
                shutil.rmtree(old, ignore_errors=True)
    return path
