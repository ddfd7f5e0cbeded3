"""The report page in a real browser (headless Chromium through Playwright): it loads from disk with no console
errors and no request leaving the machine, and its 3D view draws and changes with the slider."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from twistcap.report import write_report

from .conftest import copied_run

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is part of the test extra")
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on this machine (apt-get install chromium)")]


@pytest.fixture(scope="module")
def report_page(marker_run, tmp_path_factory) -> Path:
    return write_report(copied_run(marker_run, tmp_path_factory.mktemp("report")))


def _canvas_png(page) -> np.ndarray:
    import cv2

    data = page.locator("#view3d").screenshot()
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def test_the_report_opens_offline_draws_and_follows_the_slider(report_page):
    errors, requests = [], []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page()
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))

        def route(r):
            if not r.request.url.startswith(("file:", "data:")):
                requests.append(r.request.url)
                return r.abort()
            return r.continue_()

        page.route("**/*", route)
        t0 = time.perf_counter()
        page.goto(report_page.as_uri())
        page.wait_for_function("window.twistcapViewer && window.twistcapViewer.ready", timeout=10_000)
        load_s = time.perf_counter() - t0
        first = _canvas_png(page)
        assert first.std() > 5  # not blank: floor, camera, markers, links, flows
        page.locator("#slider").fill("20")  # fires input: the view redraws at frame position 20
        moved = _canvas_png(page)
        assert np.abs(moved.astype(int) - first.astype(int)).mean() > 0.2
        assert "frame 20" in page.locator("#frame-label").inner_text()
        page.locator("#play").click()
        page.wait_for_timeout(400)
        assert page.locator("#slider").input_value() != "20"  # playing at the recording's rate
        browser.close()
    assert errors == []
    assert requests == []
    assert load_s < 10  # the 300-frame page's figure is a benchmark (benchmarks/bench_report.py)
