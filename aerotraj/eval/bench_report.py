"""`aerotraj bench report`: how long a mission's report.html takes to open in headless Chromium
until its 3D view has drawn (aerotraj.report_view3d), and how big it is, against the goals.

Chromium is Debian's package (bin/test installs it), driven through Playwright (the dev extra),
WebGL drawn on the CPU by SwiftShader, as on a machine without a GPU.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from aerotraj.errors import require

GOALS = {"load_s": 3.0, "size_mb": 25.0}
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
VIEWPORT = {"width": 1200, "height": 900}


def chromium(playwright):
    """The system's Chromium, headless, with a fresh empty profile (Playwright's launch)."""
    exe = shutil.which("chromium")
    require(exe is not None, "chromium", None, "must be on PATH: Debian's package (bin/test installs it with apt-get)")
    return playwright.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)


def open_report(browser, html: Path, errors: list[str]):
    """(page, seconds from navigation until the 3D view has drawn) of `html` in a new page; the
    page's console errors and uncaught exceptions are appended to `errors`."""
    page = browser.new_page(viewport=VIEWPORT)
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    t0 = time.perf_counter()
    page.goto(Path(html).resolve().as_uri())
    page.wait_for_selector("#view3d[data-ready]", timeout=60_000)
    return page, time.perf_counter() - t0


def run(report: str = "runs/demo/report.html", repeats: int = 3) -> dict:
    """Open `report` `repeats` times (a new page each, one browser) and time each."""
    from playwright.sync_api import sync_playwright

    path = Path(report)
    require(path.is_file(), "report", report, "must be a report.html (bin/aerotraj demo writes runs/demo/report.html)")
    require(repeats >= 1, "repeats", repeats, "must be >= 1")
    times, errors = [], []
    with sync_playwright() as p:
        browser = chromium(p)
        try:
            for _ in range(repeats):
                page, seconds = open_report(browser, path, errors)
                times.append(seconds)
                page.close()
        finally:
            browser.close()
    size_mb = path.stat().st_size / 1e6
    return {"report": str(path), "size_mb": round(size_mb, 2), "load_s": {"median": round(float(np.median(times)), 3),
            "max": round(max(times), 3)}, "console_errors": errors, "goals": GOALS,
            "meets_goals": float(np.median(times)) < GOALS["load_s"] and size_mb < GOALS["size_mb"] and not errors}
