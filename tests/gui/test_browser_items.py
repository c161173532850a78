"""Issue 12, items 1-10: one real-browser test each (headless chromium, keyboard and mouse as an
annotator uses them). Each failed on the code before its fix (``PYTHONPATH=/work/main``: the
tests find widgets through ``w()``, which also reads the old, unsplit session)."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

from .browser import CANVAS, JS_HAS_NODE, notices, open_page, row, wait_until

pytestmark = pytest.mark.browser


def w(s, name):
    """A session widget or attribute by name: on the session itself (old code) or on one of its panels."""
    for holder in (s, *(getattr(s, t, None) for t in ("browser", "labelling", "layers", "pipeline", "model", "tools"))):
        if holder is not None and hasattr(holder, name) and not callable(getattr(type(holder), name, None)):
            return getattr(holder, name)
    raise AttributeError(name)


@pytest.fixture
def tab(browser, client_app, server):
    pg = open_page(browser, server.get_port())
    wait_until(lambda: client_app.sessions, 30, "session")
    s = next(iter(client_app.sessions.values()))
    assert s.wait_idle(60)
    pg.wait_for_function(JS_HAS_NODE, arg="/scan/rod/points", timeout=30_000)
    yield pg, s
    pg.context.close()


def focus_canvas(pg):
    bb = pg.locator(CANVAS).bounding_box()
    pg.mouse.click(bb["x"] + bb["width"] * 0.5, bb["y"] + bb["height"] * 0.8)


def choose(pg, label, option):
    pg.get_by_role("combobox", name=label).click()
    pg.get_by_role("option", name=option, exact=True).click()


def test_1_auto_advance_never_dead_ends_and_the_app_opens_at_the_start(tab, client_app):
    pg, s = tab
    store = client_app.ws.store
    unl = store.scan_ids("unlabelled")
    assert s.scan_id == unl[0], "the app opens on the first scan to label"
    choose(pg, "Filter", "Unlabelled")
    wait_until(lambda: w(s, "filter_dd").value == "Unlabelled", what="filter")
    s.go_to(unl[-1])  # the last unlabelled scan in order
    assert s.wait_idle(60)
    focus_canvas(pg)
    pg.keyboard.press("3")
    wait_until(lambda: store.current_label(unl[-1]) is not None, what="label on the last scan")
    wait_until(lambda: s.scan_id != unl[-1], what="advance past the end of the filter")
    assert s.scan_id in unl[:-1] and store.current_label(s.scan_id) is None
    assert s.wait_idle(60)
    pg.get_by_text(re.compile(r"Scan \d+ of \d+ in")).first.wait_for(timeout=10_000)
    assert "not in this filter" not in w(s, "scan_dd").value
    before = s.scan_id
    focus_canvas(pg)
    pg.keyboard.press("n")
    wait_until(lambda: s.scan_id != before, what="N moves on")
    assert store.current_label(before) is None, "N relabelled nothing"


def test_2_unsure_is_bound_to_the_scan_it_was_pressed_on(tab, client_app):
    pg, s = tab
    store = client_app.ws.store
    a = s.scan_id
    focus_canvas(pg)
    pg.keyboard.press("u")
    time.sleep(0.3)
    pg.keyboard.press("n")
    wait_until(lambda: s.scan_id != a, what="next scan")
    b = s.scan_id
    assert s.wait_idle(60)
    focus_canvas(pg)
    pg.keyboard.press("2")
    wait_until(lambda: store.current_label(b) is not None, what="label on the second scan")
    time.sleep(0.5)
    assert [f.flag for f in store.flag_history(a)] == ["unsure"], "the flag belongs to the scan U was pressed on"
    assert store.flag_history(b) == []


def test_3_arrow_keys_on_a_slider_do_not_move_the_camera(tab):
    pg, s = tab
    pg.get_by_role("tab", name="Pipeline").click()
    time.sleep(1.0)
    cam0 = np.asarray(s.client.camera.position).copy()
    k0 = w(s, "k_slider").value
    slider = row(pg, "k (normals)").locator("[role=slider]")
    slider.focus()
    for _ in range(3):
        pg.keyboard.press("ArrowRight")
    for _ in range(2):
        pg.keyboard.press("ArrowUp")
    wait_until(lambda: w(s, "k_slider").value > k0, what="the slider moved")
    time.sleep(1.0)
    cam1 = np.asarray(s.client.camera.position)
    assert np.allclose(cam0, cam1, atol=1e-3), f"camera moved from {cam0} to {cam1}"


def test_4_out_of_range_values_are_refused_with_a_message(tab):
    pg, s = tab
    pg.get_by_role("tab", name="Pipeline").click()
    p0 = s.result.config.features.p
    box = row(pg, "p (features)").locator("input.mantine-NumberInput-input")
    box.fill("99999")
    box.press("Enter")
    wait_until(lambda: any("p (features)" in t and "10000" in t for t in notices(pg)), 15, "a message naming the range")
    assert s.wait_idle(60)
    assert s.result.config.features.p == p0 and s.cfg.features.p == p0
    wait_until(lambda: w(s, "p_slider").value == p0, what="the widget back at the last valid value")


def test_6_enter_in_jump_to_jumps(tab, client_app):
    pg, s = tab
    target = client_app.ws.store.scan_ids("all")[5]
    assert s.scan_id != target
    box = row(pg, "Jump to (id or name)").locator("input")
    box.fill(str(target))
    box.press("Enter")
    wait_until(lambda: s.scan_id == target, 15, "jumped on Enter")


def test_7_png_export_has_the_viewer_background_at_the_chosen_size(tab):
    from PIL import Image

    pg, s = tab
    pg.get_by_role("tab", name="Tools").click()
    for label, v in (("PNG width", "400"), ("PNG height", "300")):
        box = row(pg, label).locator("input")
        box.fill(v)
        box.press("Enter")
    time.sleep(0.5)
    with pg.expect_download(timeout=90_000) as dl:
        pg.get_by_role("button", name="Screenshot (PNG)").click()
    img = np.asarray(Image.open(dl.value.path()).convert("RGB"))
    assert img.shape[:2] == (300, 400)
    corners = np.concatenate([img[:10, :10].reshape(-1, 3), img[-10:, -10:].reshape(-1, 3)])
    assert corners.mean() > 200, f"background {corners.mean(axis=0)} is not the viewer's white"


def test_8_exports_download_directly_and_their_toasts_go_away(tab):
    pg, s = tab
    pg.get_by_role("tab", name="Tools").click()
    names = []
    for button in ("Export labels + features (CSV)", "Export scene (.viser)"):
        with pg.expect_download(timeout=60_000) as dl:
            pg.get_by_role("button", name=button).click()
        names.append(dl.value.suggested_filename)
    assert names[0].endswith(".csv") and names[1].endswith(".viser")
    wait_until(lambda: not any("Receiv" in t for t in notices(pg)), 15, "download toasts gone")


def test_9_the_suggestion_is_said_as_the_annotator_thinks(tab, client_app):
    pg, s = tab
    ws = client_app.ws
    rec = ws.active_model()
    assert rec is not None
    # A prediction below 0 degrees (an extrapolating model) for the shown scan.
    ws.store.put_predictions(rec.version, [(s.scan_id, -3.0, 2.7)])
    s.go_to(s.scan_id)
    assert s.wait_idle(60)
    text = w(s, "suggest_md").content
    pg.get_by_text("suggests").first.wait_for(timeout=30_000)
    assert "-3" not in text and "°" in text
    assert re.search(r"0° \(key 0\)", text), text
    assert re.search(r"± 0\.06 states", text), text


def test_10_the_retrain_toast_says_how_long_it_took(tab, client_app):
    pg, s = tab
    pg.get_by_role("tab", name="Model").click()
    pg.get_by_role("button", name="Retrain").click()
    # The job as the server runs it: from the click's arrival to the toast going out.
    wait_until(lambda: client_app.training.running, 30, "training started")
    t_start = time.monotonic()
    wait_until(lambda: any("trained" in t for t, _, _ in client_app.notifications), 180, "the end-of-training notice")
    took = time.monotonic() - t_start
    wait_until(lambda: any("trained" in t for t in notices(pg)), 60, "the toast on the page")
    text = next(t for t in notices(pg) if "trained" in t)
    m = re.search(r"(\d+\.\d) s\)", text)  # tenths: "0 s" after seconds of waiting was the complaint
    assert m, text
    assert abs(float(m.group(1)) - took) <= 0.2 * took + 0.25, (text, took)
