"""Access tokens and the sign-in prompt (fake websocket browsers; the real browser test is in
test_browser.py). A browser that has not signed in gets only the prompt: no session, no scene,
no controls, no broadcast notifications, and nothing it sends can write."""

from __future__ import annotations

import contextlib
import io
import time

import pytest

from cpd_viewer.gui.auth import TOKEN_KEY, AccessPolicy, is_loopback, parse_token
from cpd_viewer.gui.tabs.label import ANNOTATOR_KEY

from .fake_client import FakeClient

TOKEN = "s3cret-token-123"


def test_loopback_hosts():
    for h in ("127.0.0.1", "127.0.0.2", "localhost", "::1", "[::1]"):
        assert is_loopback(h), h
    for h in ("0.0.0.0", "192.168.1.10", "10.0.0.1", "::", "example.org", ""):
        assert not is_loopback(h), h


def test_token_specs_and_constant_time_check():
    assert parse_token("abcdefgh") == ("abcdefgh", None)
    assert parse_token("ana=abcdefgh") == ("abcdefgh", "ana")
    for bad in ("short", "=abcdefgh", "ana=short"):
        with pytest.raises(ValueError):
            parse_token(bad)
    p = AccessPolicy.from_specs(["ana=abcdefgh", "12345678"])
    assert p.required and p.check("abcdefgh") == (True, "ana") and p.check(" 12345678 ") == (True, None)
    assert p.check("abcdefgX") == (False, None) and p.check(None) == (False, None) and p.check("") == (False, None)
    g1, g2 = AccessPolicy.generated(), AccessPolicy.generated()
    assert g1.required and set(g1.tokens) != set(g2.tokens) and len(next(iter(g1.tokens))) >= 20
    assert not AccessPolicy.open().required


@pytest.fixture
def locked_app(server, ws):
    from cpd_viewer.gui.app import ViewerApp

    a = ViewerApp(
        server,
        ws,
        per_client=True,
        budget=30_000,
        access=AccessPolicy.from_specs([TOKEN, "bo=bo-token-99"]),
        storage_timeout_s=1.0,
    )
    yield a
    a.close()


def modal_titled(c: FakeClient, title: str):
    return c.wait_for(lambda: next((m for m in c.modals.values() if m["title"] == title), None), 20, f"modal {title!r}")


def test_without_a_token_a_browser_sees_only_the_prompt(locked_app, server):
    c = FakeClient(server.get_port())
    try:
        modal_titled(c, "Sign in to cpd_viewer")
        time.sleep(0.5)
        assert not locked_app.sessions
        assert not any(n.startswith("/scan") for n in c.scene), "scene content before sign-in"
        labels = {e.get("props", {}).get("label") for e in c.gui.values()}
        assert {"Access token", "Your name", "Start"} <= labels
        assert not ({"Filter", "Upload scan", "Retrain", "Angle (°)"} & labels)
        assert not c.commands, "hotkeys registered before sign-in"
        assert any("token" in js for js in c.scripts)  # the URL token is moved into storage
        # A broadcast does not reach it.
        locked_app.notify("Model v9 trained", "for signed-in browsers only")
        time.sleep(0.3)
        assert not any("v9" in str(n.get("props", {}).get("title")) for n in c.notifications)
        # A wrong token: a message, still no session.
        c.set_value("Access token", "wrong-token-000")
        c.set_value("Your name", "mallory")
        time.sleep(0.2)
        c.click("Start")
        c.markdown_containing("not valid")
        assert not locked_app.sessions
        # The right one: the session is built, under the given name.
        c.set_value("Access token", TOKEN)
        time.sleep(0.2)
        c.click("Start")
        c.wait_for(lambda: locked_app.sessions, 30, "session after sign-in")
        s = next(iter(locked_app.sessions.values()))
        assert s.wait_idle(60) and s.annotator == "mallory"
        c.wait_for(lambda: not c.modals, 10, "modal closed")
        c.wait_for(lambda: "/scan/rod/points" in c.scene, 30, "scene after sign-in")
        assert c.storage.get(TOKEN_KEY) == TOKEN and c.storage.get(ANNOTATOR_KEY) == "mallory"
    finally:
        c.close()


def test_a_remembered_token_signs_in_without_the_prompt_and_a_bound_name_is_fixed(locked_app, server):
    c = FakeClient(server.get_port(), storage={TOKEN_KEY: "bo-token-99"})
    try:
        c.wait_for(lambda: locked_app.sessions, 30, "session from the stored token")
        s = next(iter(locked_app.sessions.values()))
        assert s.wait_idle(60)
        assert not c.modals
        assert s.annotator == "bo" and s.labelling.annotator_text.disabled
        s.labelling.auto_cb.value = False
        sid = s.scan_id
        c.trigger("Label 90°")
        c.wait_for(lambda: locked_app.ws.store.current_label(sid) is not None, 20, "hotkey label")
        assert locked_app.ws.store.current_label(sid).annotator == "bo"
    finally:
        c.close()


def test_a_stale_token_gets_the_prompt(locked_app, server):
    c = FakeClient(server.get_port(), storage={TOKEN_KEY: "old-token-from-yesterday", ANNOTATOR_KEY: "ana"})
    try:
        modal_titled(c, "Sign in to cpd_viewer")
        assert c.element("Your name")["value"] == "ana"
        assert not locked_app.sessions
    finally:
        c.close()


def test_open_app_asks_for_the_annotator_instead_of_the_os_user(server, ws):
    from cpd_viewer.gui.app import ViewerApp

    a = ViewerApp(server, ws, per_client=True, budget=30_000, storage_timeout_s=1.0)
    c = FakeClient(server.get_port())
    try:
        modal_titled(c, "Sign in to cpd_viewer")
        labels = {e.get("props", {}).get("label") for e in c.gui.values()}
        assert "Access token" not in labels and "Your name" in labels
        c.click("Start")  # no name: refused
        c.markdown_containing("Type your name")
        assert not a.sessions
        c.set_value("Your name", "ana")
        time.sleep(0.2)
        c.click("Start")
        c.wait_for(lambda: a.sessions, 30, "session")
        assert next(iter(a.sessions.values())).annotator == "ana"
    finally:
        c.close()
        a.close()


def test_a_remembered_name_skips_the_prompt(server, ws):
    from cpd_viewer.gui.app import ViewerApp

    a2 = ViewerApp(server, ws, per_client=True, budget=30_000, storage_timeout_s=1.0)
    c2 = FakeClient(server.get_port(), storage={ANNOTATOR_KEY: "ana"})
    try:
        c2.wait_for(lambda: a2.sessions, 30, "session from the remembered name")
        assert next(iter(a2.sessions.values())).annotator == "ana" and not c2.modals
    finally:
        c2.close()
        a2.close()


def test_a_shared_session_without_a_name_refuses_to_label(server, ws):
    from cpd_viewer.gui.app import ViewerApp

    a = ViewerApp(server, ws, per_client=False)
    try:
        s = a.shared
        assert s.wait_idle(60) and s.annotator == ""
        sid = s.scan_id
        s.labelling.angle_group.value = "90"
        assert ws.store.current_label(sid) is None
        assert any(t == "Who is labelling?" for t, _, _ in a.notifications)
        s.labelling.annotator_text.value = "ana"
        s.labelling.angle_group.value = "90"
        assert ws.store.current_label(sid).annotator == "ana"
    finally:
        a.close()


def test_serve_refuses_shared_with_a_token_and_bad_tokens(ws_dir):
    from cpd_viewer.gui.app import ServeError, serve

    with pytest.raises(ServeError, match="shared"):
        serve(ws_dir, host="127.0.0.1", port=0, shared=True, tokens=["abcdefgh"], block=False)
    with pytest.raises(ServeError, match="8 characters"):
        serve(ws_dir, host="127.0.0.1", port=0, tokens=["short"], block=False)


def test_serve_with_a_token_prints_the_url_with_it(ws_dir, capsys):
    from cpd_viewer.gui.app import serve

    with contextlib.redirect_stderr(io.StringIO()):
        server, app = serve(ws_dir, host="127.0.0.1", port=0, tokens=["ana=abcdefgh123"], block=False)
    try:
        out = capsys.readouterr().out
        assert f"http://127.0.0.1:{server.get_port()}/?token=abcdefgh123" in out
        assert "ana sign in under their own names" in out
        assert app.context.access.required
    finally:
        app.close()
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()


def test_a_non_loopback_host_gets_a_generated_token():
    from cpd_viewer.gui.app import access_for

    assert not access_for("127.0.0.1", ()).required
    p = access_for("0.0.0.0", ())
    assert p.required and len(p.tokens) == 1
    assert access_for("192.168.1.5", ("abcdefgh",)).tokens == {"abcdefgh": None}
