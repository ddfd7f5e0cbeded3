"""The manual's references resolve, and the synth reference names every option there is."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SOURCES = [*sorted((ROOT / "src" / "twistcap").rglob("*.py")), *sorted((ROOT / "benchmarks").glob("*.py"))]

LINK = re.compile(r"\]\(([^)\s]+)\)")  # markdown [text](target)
REPO_PATH = re.compile(r"\b((?:docs|tests|benchmarks|src/twistcap)/[A-Za-z0-9_./-]+\.(?:py|md|toml))\b")


def _local_links(path: Path) -> list[str]:
    targets = [t.split("#")[0] for t in LINK.findall(path.read_text(encoding="utf-8"))]
    return [t for t in targets if t and "://" not in t and not t.startswith("mailto:")]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_link_in_the_docs_resolves(doc):
    missing = [t for t in _local_links(doc) if not (doc.parent / t).exists()]
    assert not missing, f"{doc.name} links to missing files: {missing}"


def test_every_repository_path_named_in_code_and_docs_exists():
    named = {(f.relative_to(ROOT), p) for f in DOCS + SOURCES for p in REPO_PATH.findall(f.read_text(encoding="utf-8"))}
    missing = sorted((str(f), p) for f, p in named if not (ROOT / p).exists())
    assert not missing, missing


def test_the_link_checks_find_a_missing_file(tmp_path):
    doc = tmp_path / "a.md"
    doc.write_text("see [the method](method.md) and [the web](https://example.org)\n", encoding="utf-8")
    assert _local_links(doc) == ["method.md"]
    assert REPO_PATH.findall("checked by tests/test_missing.py.") == ["tests/test_missing.py"]


def test_the_synth_reference_names_every_option():
    from twistcap.synth.config import LightingConfig, ParametricMotion, SensorConfig, SynthConfig

    text = (ROOT / "docs" / "synth.md").read_text(encoding="utf-8")
    for cls in (SynthConfig, ParametricMotion, LightingConfig, SensorConfig):
        for f in dataclasses.fields(cls):
            table = f.name in ("parametric", "lighting", "sensor")  # documented as a [table] of its own
            assert (f"`[{f.name}]`" if table else f"`{f.name}`") in text, \
                f"docs/synth.md does not describe {cls.__name__}.{f.name}"
