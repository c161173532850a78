"""The serve and demo commands (the demo build itself runs in the session fixture)."""

from __future__ import annotations

import argparse
import contextlib
import io
import json

import pytest

from cpd_viewer.commands import demo
from cpd_viewer.errors import CpdError


def test_demo_marker_and_reuse(ws_dir, capsys):
    info = json.loads((ws_dir / demo.MARKER).read_text())
    assert info["scans"] == 42 and info["labelled"] == 28 and info["fasteners"] == 3
    assert not (ws_dir / demo.BUILDING).exists()
    args = argparse.Namespace(workspace=str(ws_dir), rebuild=False, no_serve=True, fasteners=3, labelled=2, repeats=1,
                              scale=0.25, seed=7, host="127.0.0.1", port=0, shared=False, annotator=None)
    assert demo.run(args) == 0
    assert "using the demo" in capsys.readouterr().err


def test_demo_refuses_a_foreign_directory(tmp_path):
    (tmp_path / "precious.txt").write_text("not a demo")
    with pytest.raises(CpdError, match="not a cpd_viewer demo"):
        demo.build_demo(tmp_path, fasteners=1, labelled=1, scale=0.1)
    assert (tmp_path / "precious.txt").exists()


def test_serve_prints_the_url_and_serves(ws_dir, capsys):
    from cpd_viewer.gui.app import serve

    with contextlib.redirect_stderr(io.StringIO()):
        server, app = serve(ws_dir, host="127.0.0.1", port=0, block=False)
    try:
        out = capsys.readouterr().out
        assert f"http://127.0.0.1:{server.get_port()}/" in out and "42 scans" in out
        assert app.per_client and app.shared is None
    finally:
        app.close()
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()


def test_empty_workspace_session_says_what_to_do(tmp_path, server):
    from cpd_viewer.gui.app import ViewerApp
    from cpd_viewer.workspace import Workspace

    ws = Workspace.init(tmp_path / "empty")
    app = ViewerApp(server, ws, per_client=False)
    s = app.shared
    assert s.scan_id is None and "No scans" in s.browser.info_md.content
    s.labelling.angle_group.value = "90"  # labelling with no scan is a notice, not a crash
    s.browser.nav.value = "Next ▶"
    s.model.retrain_btn.value = True
    app.training.future.result(timeout=60)
    assert any(t == "No scan" for t, _, _ in app.notifications)
    assert any(t == "Retrain failed" for t, _, _ in app.notifications)
    app.close()
    ws.close()
