"""Fixtures for the app tests: a small hand-made workspace (built once, copied per test), servers."""

from __future__ import annotations

import contextlib
import io
import shutil
from pathlib import Path

import pytest

SCALE = 0.25
"""Synthetic camera scale of the test scans: 320 x 256 pixels, ~75k points (browser tests stay fast)."""


def build_synthetic_workspace(root: Path) -> Path:
    """The demo builder on a small scale: 3 synthetic fasteners x 14 states, 2 labelled, p = 200."""
    from cpd_viewer.commands.demo import build_demo
    from cpd_viewer.config import PipelineConfig, config_with
    from cpd_viewer.workspace import TrainingSettings

    return build_demo(
        root,
        fasteners=3,
        labelled=2,
        repeats=1,
        scale=SCALE,
        seed=7,
        cfg=config_with(PipelineConfig(), ["features.p=200"]),
        training=TrainingSettings(n_members=2, cv_folds=3, max_iter=60),
        log=lambda m: None,
        progress=False,
    )


@pytest.fixture(scope="session")
def ws_template(tmp_path_factory) -> Path:
    """A built synthetic workspace with features and a trained model (read only: use ``ws_dir``)."""
    return build_synthetic_workspace(tmp_path_factory.mktemp("gui") / "ws")


@pytest.fixture
def ws_dir(ws_template, tmp_path) -> Path:
    """A private copy of the built workspace (tests write labels to it)."""
    dest = tmp_path / "ws"
    shutil.copytree(ws_template, dest)
    return dest


@pytest.fixture
def ws(ws_dir):
    from cpd_viewer.workspace import Workspace

    w = Workspace.open(ws_dir)
    yield w
    w.close()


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
