"""Fixtures for the docstring examples (``--doctest-modules``) and the README's example."""

from __future__ import annotations

from pathlib import Path

import pytest
from _pytest.doctest import DoctestItem


@pytest.fixture(scope="session")
def example_recording(tmp_path_factory) -> Path:
    """12 frames of the built-in example (the README and the docstrings use it)."""
    from twistcap.demo import render_example

    return render_example(tmp_path_factory.mktemp("example") / "recording", frames=12)


@pytest.fixture(autouse=True)
def _doctests_run_in_a_temporary_folder(request, tmp_path, monkeypatch):
    """Examples write files where they stand; let them stand in a fresh folder."""
    if isinstance(request.node, DoctestItem):
        monkeypatch.chdir(tmp_path)
