"""``cpd-viewer features``: computes only the missing vectors, stores predictions, one-line errors."""

from __future__ import annotations

from cpd_viewer.workspace import Workspace


def test_cli_features_computes_only_what_is_missing(ws_dir, capsys, tmp_path):
    from cpd_viewer.cli import main

    ws = Workspace.open(ws_dir)
    ids = ws.store.scan_ids("all")[:3]
    for i in ids:
        ws.cache.discard(ws.store.get_scan(i).sha256, ws.feature_key)
        assert ws.features_of(i) is None
    ws.close()
    assert main(["features", str(ws_dir), "--workers", "1", "--predict"]) == 0
    out = capsys.readouterr().out
    assert "features (gap-plus" in out and "3 computed, 0 failed" in out and "already cached" in out
    assert "predictions stored" in out
    ws = Workspace.open(ws_dir)
    assert all(ws.features_of(i) is not None for i in ids)
    ws.close()
    assert main(["features", str(tmp_path / "nope")]) == 1
    err = capsys.readouterr().err
    assert "not a cpd_viewer workspace" in err and "Traceback" not in err
