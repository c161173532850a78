"""``cpd-viewer serve``: the app on a workspace prints its URL and serves; an empty workspace says
what to do; a missing one is a one-line error."""

from __future__ import annotations

import contextlib
import io


def test_serve_prints_the_url_and_serves(demo_dir, capsys):
    from cpd_viewer.gui.app import serve

    with contextlib.redirect_stderr(io.StringIO()):
        server, app = serve(demo_dir, host="127.0.0.1", port=0, block=False)
    try:
        out = capsys.readouterr().out
        assert f"http://127.0.0.1:{server.get_port()}/" in out and "28 scans" in out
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


def test_serve_of_a_missing_workspace_is_one_line(tmp_path, capsys):
    from cpd_viewer.cli import main

    assert main(["serve", str(tmp_path / "nope")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "not a cpd_viewer workspace" in err[0]
    assert not (tmp_path / "nope").exists()
