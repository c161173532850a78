"""Real browser: the Template tab moves a region and the rod point count changes (issue 9, section 5)."""

from __future__ import annotations

import time

import pytest

from .browser import JS_HAS_NODE, open_page, row, wait_until

pytestmark = pytest.mark.browser


def test_moving_a_region_in_the_template_tab_changes_the_rod_points(browser, client_app, server):
    pg = open_page(browser, server.get_port())
    try:
        t0 = time.monotonic()
        while not client_app.sessions and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        s = next(iter(client_app.sessions.values()))
        tab = s.template_tab
        assert s.wait_idle(60) and not tab.live and tab.last is None  # off until asked for
        tab.live_cb.value = True  # "Show and check live" (synced to the page)
        assert s.wait_idle(60) and tab.worker.wait_idle(60) and tab.last is not None
        pg.wait_for_function(JS_HAS_NODE, arg="/scan/template_edit/regions", timeout=30_000)
        rod0 = tab.last.metrics["rod"]["points_full"]
        pg.get_by_role("tab", name="Template").click()
        pg.get_by_text(f"rod points {rod0}").first.wait_for(timeout=30_000)
        tab.region_dd.value = "insulation_block"  # the dropdown (synced to the page)
        wait_until(lambda: pg.evaluate(JS_HAS_NODE, "/scan/template_edit/gizmo"), what="the region's gizmo")
        # type the move: 12 mm down (the vector's third box)
        z = row(pg, "Move (mm)").locator("input").nth(2)
        z.fill("-12")
        z.press("Enter")
        wait_until(
            lambda: tab.edits and tab.worker.idle and tab.last.metrics["rod"]["points_full"] > rod0 + 500,
            timeout=60,
            what="rod points after the move",
        )
        rod1 = tab.last.metrics["rod"]["points_full"]
        pg.get_by_text(f"rod points {rod1}").first.wait_for(timeout=30_000)
        assert pg.get_by_text("FAIL on").first.is_visible()
    finally:
        pg.context.close()
