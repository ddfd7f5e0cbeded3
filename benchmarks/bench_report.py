"""The report of a 300-frame two-arm run: page size, time to open in headless Chromium until the 3D view has
drawn, time to write the page and the overlay video (once, after the run), and the overlay's decoded frames.

    python benchmarks/bench_report.py          # needs Chromium (apt-get install chromium) and playwright
"""

from __future__ import annotations

import shutil
import statistics
import sys
import time

from _common import OUT, recording, save, table


def main() -> int:
    import cv2
    from playwright.sync_api import sync_playwright

    from twistcap import load_config, open_recording, run
    from twistcap.report import write_overlay, write_report

    path = recording("report-300", frames=300, **{"parametric.twist_hz": 0.6})
    out = OUT / "runs" / "report-300"
    shutil.rmtree(out, ignore_errors=True)
    session = run(open_recording(path), load_config(path / "markers.toml"), out).session
    t0 = time.perf_counter()
    page = write_report(out)
    report_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    video = write_overlay(out)
    overlay_s = time.perf_counter() - t0
    cap = cv2.VideoCapture(str(video))
    decoded = 0
    while cap.read()[0]:
        decoded += 1
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    opens = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        for _ in range(5):
            tab = browser.new_page()
            t0 = time.perf_counter()
            tab.goto(page.as_uri())
            tab.wait_for_function("window.twistcapViewer && window.twistcapViewer.ready")
            opens.append(time.perf_counter() - t0)
            tab.close()
        browser.close()
    rows = [(session["frames_processed"], f"{page.stat().st_size / 1e6:.1f}",
             f"{(out / 'flows.npz').stat().st_size / 1e6:.2f}", f"{statistics.median(opens):.2f}", f"{max(opens):.2f}",
             f"{report_s:.1f}", f"{overlay_s:.1f}", decoded)]
    print(table(rows, ("frames", "report.html MB", "flows.npz MB", "open in Chromium s (median of 5)", "worst s",
                       "write report s", "write overlay s", "overlay frames decoded")))
    save("report", {"frames": session["frames_processed"], "open_s": opens, "report_s": report_s,
                    "overlay_s": overlay_s, "overlay_frames": decoded, "page_bytes": page.stat().st_size})
    return 0


if __name__ == "__main__":
    sys.exit(main())
