"""A browser that renders WebGL in software (headless chromium here: SwiftShader) gets the app's
smaller display budget, with a note in its Layers tab; the app can keep one budget everywhere."""

from __future__ import annotations

import contextlib
import io

import pytest

from .browser import JS_HAS_NODE, open_page, wait_until

pytestmark = pytest.mark.browser


@pytest.mark.parametrize("software_budget", [20_000, None])
def test_a_software_renderer_gets_the_software_budget(browser, server, ws, software_budget):
    from cpd_viewer.gui.app import ViewerApp

    app = ViewerApp(server, ws, per_client=True, annotator="tester", budget=60_000, software_budget=software_budget)
    pg = open_page(browser, server.get_port())
    try:
        wait_until(lambda: app.sessions, 30, "session")
        s = next(iter(app.sessions.values()))
        pg.wait_for_function(JS_HAS_NODE, arg="/scan/raw/points", timeout=30_000)
        n = s.scan.n_points
        assert n > 60_000
        if software_budget is None:
            wait_until(lambda: s.wait_idle(1) and s.ctx.counts.get("raw") == (60_000, n), 30, "60k drawn")
            assert s.layers.renderer_md.content == ""
            return
        wait_until(lambda: s.ctx.budget == 20_000, 30, "software budget")
        wait_until(lambda: s.wait_idle(1) and s.ctx.counts.get("raw") == (20_000, n), 30, "20k drawn")
        assert s.layers.budget_num.value == 20_000
        pg.get_by_role("tab", name="Layers").click()
        pg.get_by_text("draws 3D in software (SwiftShader").wait_for(timeout=10_000)
        # The annotator's own choice stands: raising the budget is not undone.
        s.layers.budget_num.value = 50_000
        wait_until(lambda: s.wait_idle(1) and s.ctx.counts.get("raw") == (50_000, n), 30, "50k drawn")
        assert not s.layers.use_renderer("SwiftShader")
    finally:
        pg.context.close()
        with contextlib.redirect_stdout(io.StringIO()):
            app.close()


def test_renderer_names():
    from cpd_viewer.gui.client_js import is_software_renderer

    assert is_software_renderer(
        "ANGLE (Google, Vulkan 1.3.0 (SwiftShader Device (Subzero) (0x0000C0DE)), SwiftShader driver)"
    )
    assert is_software_renderer("llvmpipe (LLVM 15.0.6, 256 bits)")
    assert is_software_renderer("ANGLE (Microsoft, Microsoft Basic Render Driver Direct3D11 vs_5_0 ps_5_0, D3D11)")
    assert not is_software_renderer("ANGLE (NVIDIA, NVIDIA GeForce RTX 3080 Direct3D11 vs_5_0 ps_5_0, D3D11)")
    assert not is_software_renderer("Apple M1")
    assert not is_software_renderer(None) and not is_software_renderer("")
