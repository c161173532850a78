"""The Line tab: the strip of an inspection's fasteners, filters, zoom, a mark opens its scan
(headless, and in the browser: a click on a mark)."""

from __future__ import annotations

import re
import shutil
import time

import pytest

from .browser import open_page, wait_until


@pytest.fixture(scope="module")
def line_template(ws_template, tmp_path_factory):
    """The GUI test workspace with a line of 2 sleepers x 4 fasteners batched in two inspections."""
    from cpd_viewer.line.batch import run_batch
    from cpd_viewer.line.items import read_items
    from cpd_viewer.synth import ScannerConfig
    from cpd_viewer.synth.line import LineSpec, generate_line
    from cpd_viewer.workspace import Workspace

    root = tmp_path_factory.mktemp("linegui") / "ws"
    shutil.copytree(ws_template, root)
    manifests = generate_line(
        root / "scans" / "line",
        LineSpec(sleepers=2),
        seed=3,
        scanner_cfg=ScannerConfig(scale=0.25),
        workers=2,
        progress=False,
    )
    ws = Workspace.open(root)
    try:
        for m in manifests:
            run_batch(ws, read_items([m]), workers=2)
    finally:
        ws.close()
    return root


@pytest.fixture
def line_ws(line_template, tmp_path):
    from cpd_viewer.workspace import Workspace

    dest = tmp_path / "ws"
    shutil.copytree(line_template, dest)
    w = Workspace.open(dest)
    yield w
    w.close()


def _marks(html: str) -> list[str]:
    return re.findall(r'data-scan="(\d+)"', html)


def test_line_tab_strip_filters_zoom_and_open(server, line_ws):
    from cpd_viewer.gui.app import ViewerApp

    app = ViewerApp(server, line_ws, per_client=False, annotator="tester")
    try:
        s = app.shared
        assert s.wait_idle(60)
        tab = s.line
        assert tab.inspection_dd.value == "inspection-2" and tab.inspection_dd.options == (
            "inspection-1",
            "inspection-2",
        )
        assert len(_marks(tab.strip_html.content)) == 8 and "8 fasteners" in tab.summary_md.content
        failed = [st for st in tab.statuses if st.failed]
        assert failed
        tab.filter_cbs["failed"].value = True  # only the failed scans
        assert sorted(_marks(tab.strip_html.content)) == sorted(str(st.row.scan_id) for st in failed)
        tab.filter_cbs["failed"].value = False
        lo, _ = tab.km_range
        kms = sorted({st.row.fastener.position.km for st in tab.statuses})
        tab.zoom.value = (lo, (kms[0] + kms[1]) / 2)  # the first sleeper only
        first = [st for st in tab.statuses if st.row.fastener.position.sleeper == 0]
        assert sorted(_marks(tab.strip_html.content)) == sorted(str(st.row.scan_id) for st in first)
        tab.reset_zoom()
        assert len(_marks(tab.strip_html.content)) == 8
        target = tab.statuses[-1].row.scan_id
        tab.open_txt.value = f"{target}#123"
        assert s.scan_id == target and tab.opened == [target]
        assert s.wait_idle(60) and s.loaded_id == target
        tab.inspection_dd.value = "inspection-1"
        assert tab.statuses[0].row.inspection_id == "inspection-1"
    finally:
        app.close()


@pytest.mark.browser
def test_a_click_on_a_mark_opens_its_scan_in_the_browser(browser, server, line_ws):
    from cpd_viewer.gui.app import ViewerApp

    app = ViewerApp(server, line_ws, per_client=True, annotator="tester", budget=30_000)
    try:
        pg = open_page(browser, server.get_port())
        t0 = time.monotonic()
        while not app.sessions and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        s = next(iter(app.sessions.values()))
        assert s.wait_idle(60)
        pg.get_by_role("tab", name="Line", exact=True).click()
        marks = pg.locator("#strip .mark")
        marks.first.wait_for(timeout=30_000)
        assert marks.count() == 8
        target = int(marks.nth(5).get_attribute("data-scan"))
        assert target != s.scan_id
        marks.nth(5).click()
        wait_until(lambda: s.scan_id == target, timeout=30, what="the clicked mark's scan opened")
        wait_until(lambda: s.loaded_id == target, timeout=60, what="the clicked mark's scan loaded")
        assert s.wait_idle(60) and s.loaded_id == target and s.line.opened == [target]
        pg.context.close()
    finally:
        app.close()
