"""Fixtures for the app tests: servers and browsers (the small synthetic workspace ``ws`` / ``ws_dir``
is in ``tests/conftest.py``: the workspace and command tests use it too)."""

from __future__ import annotations

import contextlib
import io

import pytest


@pytest.fixture
def server():
    import viser

    with contextlib.redirect_stdout(io.StringIO()):
        s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    with contextlib.redirect_stdout(io.StringIO()):
        s.stop()


@pytest.fixture
def app(server, ws):
    """The app with one server-wide session (callbacks get client None)."""
    from cpd_viewer.gui.app import ViewerApp

    a = ViewerApp(server, ws, per_client=False, annotator="tester")
    assert a.shared is not None
    assert a.shared.wait_idle(60)
    yield a
    a.close()


@pytest.fixture
def client_app(server, ws):
    """The app in per-client mode (sessions appear when fake or real browsers connect)."""
    from cpd_viewer.gui.app import ViewerApp

    a = ViewerApp(server, ws, per_client=True, annotator="tester", budget=30_000)
    yield a
    a.close()


@pytest.fixture(scope="module")
def browser():
    """Headless Debian chromium through playwright (skipped where either is missing)."""
    from .browser import ARGS, CHROMIUM

    if CHROMIUM is None:
        pytest.skip("chromium not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()
