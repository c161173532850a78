"""Real-browser checks of sign-in and uploads: the printed URL with its token signs in; without
it the page shows only the prompt; an upload's outcome is one message naming the user's file."""

from __future__ import annotations

import time

import pytest

from .browser import JS_HAS_NODE, notices, open_page, wait_until

pytestmark = pytest.mark.browser

TOKEN = "browser-token-42"


@pytest.fixture
def locked_app(server, ws):
    from cpd_viewer.gui.app import ViewerApp
    from cpd_viewer.gui.auth import AccessPolicy

    a = ViewerApp(
        server,
        ws,
        per_client=True,
        budget=30_000,
        access=AccessPolicy.from_specs([f"ana={TOKEN}"]),
        storage_timeout_s=3.0,
    )
    yield a
    a.close()


def test_the_url_token_signs_in_and_leaves_the_address_bar(browser, locked_app, server):
    pg = open_page(browser, server.get_port(), f"?token={TOKEN}")
    try:
        wait_until(lambda: locked_app.sessions, 30, "session from the URL token")
        s = next(iter(locked_app.sessions.values()))
        assert s.annotator == "ana"
        pg.wait_for_function(JS_HAS_NODE, arg="/scan/rod/points", timeout=30_000)
        assert "token" not in pg.url
        pg.screenshot(path="/tmp/cpd_token_url.png")
        pg.get_by_role("button", name="135", exact=True).wait_for(timeout=30_000)
        assert pg.get_by_role("dialog").count() == 0
    finally:
        pg.context.close()


def test_without_the_token_only_the_prompt_shows(browser, locked_app, server):
    pg = open_page(browser, server.get_port())
    try:
        dialog = pg.get_by_role("dialog")
        dialog.wait_for(timeout=30_000)
        assert "Sign in" in dialog.inner_text()
        time.sleep(1.0)
        assert not locked_app.sessions
        assert not pg.evaluate(JS_HAS_NODE, "/scan")
        assert pg.get_by_role("button", name="135", exact=True).count() == 0
        assert pg.get_by_role("tab", name="Pipeline").count() == 0
        pg.screenshot(path="/tmp/cpd_signin.png")
        # Sign in by typing the token.
        dialog.locator(
            "xpath=.//label[normalize-space()='Access token']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
        ).locator("input").fill(TOKEN)
        time.sleep(0.3)
        dialog.get_by_role("button", name="Start").click()
        wait_until(lambda: locked_app.sessions, 30, "session after typing the token")
        pg.wait_for_function(JS_HAS_NODE, arg="/scan/rod/points", timeout=30_000)
        assert next(iter(locked_app.sessions.values())).annotator == "ana"
    finally:
        pg.context.close()


def test_a_failed_upload_is_one_message_with_the_users_file_name(browser, client_app, server, tmp_path):
    pg = open_page(browser, server.get_port())
    try:
        wait_until(lambda: client_app.sessions, 30, "session")
        s = next(iter(client_app.sessions.values()))
        assert s.wait_idle(60)
        bad = tmp_path / "my broken scan.ply"
        bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 10\nend_header\n1 2\n")
        pg.get_by_role("tab", name="Tools").click()
        with pg.expect_file_chooser() as fc:
            pg.get_by_role("button", name="Upload scan").click()
        fc.value.set_files(str(bad))
        wait_until(lambda: any("failed" in t.lower() for t in notices(pg)), 30, "the failure on screen")
        time.sleep(1.5)  # anything that would come after it
        texts = notices(pg)
        pg.screenshot(path="/tmp/cpd_upload_error.png")
        about = [t for t in texts if "my broken scan" in t or "uploaded successfully" in t.lower()]
        assert len(about) == 1, texts
        assert "my broken scan.ply" in about[0] and "failed" in about[0].lower()
        assert "uploaded successfully" not in about[0].lower()
        assert "/tmp" not in about[0] and str(client_app.ws.root) not in about[0]
    finally:
        pg.context.close()
