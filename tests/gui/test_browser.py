"""Real-browser smoke tests: Debian chromium driven by playwright (never `playwright install`).

Skipped where chromium or playwright is missing. Clouds stay small (hand-made scans, ~30k
points) because headless chromium rasterises WebGL in software.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from .browser import CANVAS, JS_HAS_NODE, coloured_pixels, row, wait_until

pytestmark = pytest.mark.browser


@pytest.fixture
def page(browser, client_app, server):
    ctx = browser.new_context(viewport={"width": 1400, "height": 900})
    pg = ctx.new_page()
    pg.goto(f"http://127.0.0.1:{server.get_port()}/")
    pg.wait_for_selector(CANVAS, timeout=30_000)
    pg.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=30_000)
    t0 = time.monotonic()
    while not client_app.sessions and time.monotonic() - t0 < 30:
        time.sleep(0.05)
    session = next(iter(client_app.sessions.values()))
    assert session.wait_idle(60)
    pg.wait_for_function(JS_HAS_NODE, arg="/scan/rod/points", timeout=30_000)
    yield pg, session
    ctx.close()


def test_page_layer_toggle_and_k_slider(page):
    pg, s = page
    pg.wait_for_function("() => window.__viserTestpoints.rendererInfo.render.points > 0", timeout=30_000)
    # Toggle a layer from its checkbox.
    pg.get_by_role("tab", name="Layers").click()
    pg.get_by_label("Rod points").uncheck()
    wait_until(lambda: s.layers.layer_visible["rod"] is False, what="rod hidden")
    pg.get_by_label("Rod points").check()
    wait_until(lambda: s.layers.layer_visible["rod"] is True, what="rod shown")
    # Move k in the Pipeline tab (the slider's number box).
    pg.get_by_role("tab", name="Pipeline").click()
    box = row(pg, "k (normals)").locator("input.mantine-NumberInput-input")
    box.fill("24")
    box.press("Enter")
    wait_until(lambda: s.result is not None and s.result.config.normals.k == 24, what="k=24 run")
    assert s.wait_idle(30)
    pg.get_by_text("updated in").first.wait_for(timeout=10_000)
    assert "normals" not in s.result.reused and "registration" in s.result.reused


def test_label_with_button_and_hotkey_then_undo(page, client_app):
    pg, s = page
    store = client_app.ws.store
    s.browser.filter_dd.value = "Unlabelled"
    first = s.scan_id
    assert store.current_label(first) is None
    pg.get_by_role("button", name="135", exact=True).click()
    wait_until(lambda: store.current_label(first) is not None, what="button label")
    assert store.current_label(first).angle_deg == 135
    wait_until(lambda: s.scan_id != first, what="auto-advance")
    assert s.wait_idle(30)
    second = s.scan_id
    # Hotkey: focus the 3D view, press "6" (270 degrees).
    canvas = pg.locator(CANVAS)
    bb = canvas.bounding_box()
    pg.mouse.click(bb["x"] + bb["width"] * 0.5, bb["y"] + bb["height"] * 0.75)
    pg.keyboard.press("6")
    wait_until(lambda: store.current_label(second) is not None, what="hotkey label")
    assert store.current_label(second).angle_deg == 270
    # Undo with the button, then with the hotkey.
    pg.get_by_role("button", name="Undo last action").click()
    wait_until(lambda: store.current_label(second) is None, what="undo by button")
    pg.mouse.click(bb["x"] + bb["width"] * 0.5, bb["y"] + bb["height"] * 0.75)
    pg.keyboard.press("z")
    wait_until(lambda: store.current_label(first) is None, what="undo by hotkey")
    kinds = [e.kind for e in store.label_history(first)]
    assert kinds == ["label", "retract"]


def test_retrain_in_the_browser(page, client_app):
    pg, s = page
    store = client_app.ws.store
    v0 = store.get_active_model().version
    pg.get_by_role("tab", name="Model").click()
    pg.get_by_role("button", name="Retrain").click()
    wait_until(lambda: store.get_active_model().version == v0 + 1, timeout=120, what="new model")
    pg.get_by_role("button", name="Retrain").wait_for(timeout=30_000)  # label back from 'Training…'
    pg.locator(".js-plotly-plot").first.wait_for(timeout=30_000)  # the parity plot
    assert pg.locator(".uplot").count() >= 1  # the live loss curve (the profile plot is on another tab)
    assert pg.get_by_role("progressbar").first.get_attribute("aria-valuenow") in ("100", "100.0")


def test_screenshot_has_the_coloured_layers(page, tmp_path):
    pg, s = page
    # Only the rod, big points: its green must dominate the canvas.
    for key in s.layers.layer_visible:
        s.set_layer(key, key == "rod")
    s.layers.size_sl.value = 1.5
    assert s.wait_idle(30)
    time.sleep(1.5)
    shot = pg.locator(CANVAS).screenshot()
    (tmp_path / "canvas.png").write_bytes(shot)
    green = coloured_pixels(shot, (44, 160, 44))
    assert green > 2000, f"only {green} rod-green pixels"
    # The app's own screenshot (client.get_render, PNG download).
    png = s.screenshot(height=240, width=320, timeout=60)
    assert png is not None and png[:8] == b"\x89PNG\r\n\x1a\n"
    assert coloured_pixels(png, (44, 160, 44)) > 100


def test_upload_a_scan_from_the_browser(page, client_app, tmp_path):
    from cpd_viewer.io import write_ply
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
    from cpd_viewer.synth.scanner import fastener_rng

    pg, s = page
    f = make_fastener(fastener_rng(99, 0), fastener_id=0)
    pts = scan_fastener(f, 45, "tighten", np.random.default_rng(99), ScannerConfig(scale=0.2)).scan.points
    path = write_ply(tmp_path / "from_browser.ply", pts)
    n0 = client_app.ws.store.counts().total
    pg.get_by_role("tab", name="Tools").click()
    with pg.expect_file_chooser() as fc:
        pg.get_by_role("button", name="Upload scan").click()
    fc.value.set_files(str(path))
    wait_until(lambda: client_app.ws.store.counts().total == n0 + 1, timeout=60, what="uploaded scan registered")
    wait_until(lambda: "from_browser" in (client_app.ws.store.get_scan(s.scan_id).path or ""), what="upload shown")
    assert s.wait_idle(60) and s.result is not None
