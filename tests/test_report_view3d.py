"""The report's 3D view (aerotraj.report_view3d), rendered in headless Chromium (Debian's package,
which bin/test installs) through Playwright as `aerotraj bench report` opens a report: it draws,
has no console errors, turns under a drag and recolours by error against the truth."""

import base64
import io
import json
import re
from types import SimpleNamespace

import numpy as np
import pytest

from aerotraj.errors import InputError
from aerotraj.eval.bench_report import chromium, open_report
from aerotraj.report_view3d import BACKGROUND, POINT_BUDGET, mission_view3d, view3d_html
from aerotraj.world.presets import scene_preset


def _data(fragment: str) -> dict:
    return json.loads(re.search(r'<script type="application/json" id="view3d-data">(.*?)</script>', fragment, re.S).group(1))


def _mission_page(tmp_path):
    """A report-like page holding the view of a small mission over the pyramidal scene: its truth
    samples with noise (a tenth 0.8 m off) as the model, a recon pass, a collection ring and two
    recalibrations."""
    scene = scene_preset("pyramidal")
    truth = scene.truth_points(0.3)
    model = truth + np.random.default_rng(1).normal(0, 0.03, truth.shape)
    model[::10, 0] += 0.8
    c, a = truth.mean(0), np.linspace(0, 2 * np.pi, 120)
    ring = np.column_stack([c[0] + 40 * np.cos(a), c[1] + 40 * np.sin(a), np.full_like(a, 30.0)])
    recon = np.column_stack([np.linspace(c[0] - 60, c[0] + 60, 30), np.full(30, c[1] - 50), np.full(30, 50.0)])
    result = SimpleNamespace(
        segments=[SimpleNamespace(kind="recon", positions=recon), SimpleNamespace(kind="collection", positions=ring)],
        results=[SimpleNamespace(recalibrations=({"position": ring[10].tolist()}, {"position": ring[70].tolist()}))])
    fragment = mission_view3d(result, scene, model)
    page = tmp_path / "report.html"
    page.write_text(f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>view</title></head>'
                    f'<body style="max-width:1100px;margin:2em auto">{fragment}</body></html>')
    return page, fragment, len(model)


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), int)


def test_the_view_renders_turns_and_recolours_in_headless_chromium(tmp_path):
    from playwright.sync_api import sync_playwright

    page_file, fragment, n = _mission_page(tmp_path)
    data = _data(fragment)
    assert set(data["colours"]) == {"height", "error"} and len(base64.b64decode(data["points"])) == 12 * n
    assert [p["colour"] for p in data["paths"]] == ["#4ea3ff", "#ff5a5a"] and len(data["markers"]) == 6
    errors = []
    with sync_playwright() as p:
        browser = chromium(p)  # fails, not skips, without Chromium: bin/test installs it
        try:
            page, seconds = open_report(browser, page_file, errors)
            print(f"3D view drawn {seconds:.2f} s after navigation ({page_file.stat().st_size / 1e6:.1f} MB)")
            canvas = page.locator("#view3d canvas")
            before = _pixels(canvas.screenshot())
            box = canvas.bounding_box()
            x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.mouse.move(x, y)
            page.mouse.down()
            page.mouse.move(x + 200, y + 60, steps=10)
            page.mouse.up()
            turned = _pixels(canvas.screenshot())
            page.check("input[name=view3d-colour][value=error]")
            by_error = _pixels(canvas.screenshot())
            legend_shown = page.locator('[data-colour="error"]').is_visible()
        finally:
            browser.close()
    assert not errors, errors
    background = np.array([int(BACKGROUND[i:i + 2], 16) for i in (1, 3, 5)])
    drawn = np.abs(before - background).sum(-1) > 30
    assert 0.02 < drawn.mean() < 0.9  # the model and the paths, on the background
    assert len(np.unique(before[drawn].reshape(-1, 3), axis=0)) > 200  # coloured by height, not one flat colour
    assert (np.abs(turned - before).sum(-1) > 30).mean() > 0.01  # the drag turned the view
    assert (np.abs(by_error - turned).sum(-1) > 30).mean() > 0.005 and legend_shown  # recoloured, its key shown


def test_a_model_over_the_budget_is_drawn_down_to_it_deterministically():
    points = np.random.default_rng(0).uniform(-100, 100, (POINT_BUDGET + 50_000, 3))
    first = view3d_html(points)
    assert first == view3d_html(points)
    data = _data(first)
    assert len(base64.b64decode(data["points"])) == 12 * POINT_BUDGET and set(data["colours"]) == {"height"}
    assert 'value="error"' not in first and "No truth given" in first
    assert len(first) < 9e6  # three.js and the budget's points and colours: a few MB of the report's 25


def test_bad_input_names_the_field():
    with pytest.raises(InputError, match=r"points.shape.*\(4, 2\)"):
        view3d_html(np.zeros((4, 2)))
    with pytest.raises(InputError, match=r"paths\[1\].*non-finite"):
        view3d_html(np.zeros((4, 3)), [("recon", np.zeros((2, 3))), ("collection", np.full((2, 3), np.nan))])
    with pytest.raises(InputError, match="budget.*0"):
        view3d_html(np.zeros((4, 3)), budget=0)
