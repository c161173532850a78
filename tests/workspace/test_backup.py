"""``cpd-viewer backup`` / ``restore``: a round trip keeps labels, flags, models and settings; restore
refuses a non-empty target and a damaged archive; a backup taken while another process writes
labels is a consistent snapshot."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest
from gui.fastener import build_workspace
from store._util import Child

from cpd_viewer.cli import main
from cpd_viewer.store import DB_FILE, LabelStore
from cpd_viewer.workspace import Workspace, WorkspaceError, backup_workspace, restore_workspace
from cpd_viewer.workspace.backup import MANIFEST


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """A trained hand-made workspace with labels, an undo, flags and two models."""
    root = build_workspace(tmp_path_factory.mktemp("bk") / "ws", fasteners=2, labelled=2)
    ws = Workspace.open(root)
    ids = ws.store.scan_ids("all")
    ws.store.add_label(ids[0], 270, "loosen", "ann", ws.config_hash, note="corrected")
    ws.store.undo_label(ids[1], "ann")
    ws.store.add_flag(ids[2], "bad_scan", "ann", "half the clip occluded")
    ws.store.add_flag(ids[3], "unsure", "ann")
    ws.retrain()
    ws.close()
    return root


def _state(root: Path) -> dict:
    ws = Workspace.open(root)
    ids = ws.store.scan_ids("all")
    out = {
        "counts": ws.store.counts(),
        "labels": [ws.store.label_history(i) for i in ids],
        "flags": [ws.store.flag_history(i) for i in ids],
        "models": ws.store.list_models(),
        "active": ws.store.get_active_model(),
        "predictions": ws.store.get_predictions(),
        "settings": ws.settings,
    }
    model = ws.load_model()
    out["pred"] = model.predict(np.random.default_rng(0).uniform(0, 30, (20, model.n_features_in_)))
    ws.close()
    return out


def test_round_trip_keeps_labels_flags_models_and_settings(built, tmp_path: Path) -> None:
    before = _state(built)
    rep = backup_workspace(built, tmp_path / "b.tar")
    assert rep.models == 2 and rep.labels == before["counts"].labelled and not rep.features and not rep.skipped
    with tarfile.open(tmp_path / "b.tar") as tar:
        names = tar.getnames()
    assert names[0] == MANIFEST and {"workspace.json", DB_FILE} <= set(names)
    assert sum(n.startswith("models/") for n in names) == 4 and not any(
        n.startswith(("scans/", "features/")) for n in names
    )
    dest = restore_workspace(tmp_path / "b.tar", tmp_path / "restored")
    after = _state(dest)
    for key in ("counts", "labels", "flags", "models", "active", "predictions", "settings"):
        assert after[key] == before[key], key
    np.testing.assert_array_equal(after["pred"], before["pred"])  # the same model, read from the restored files
    with LabelStore(dest / DB_FILE) as s:
        assert s.integrity_check() == "ok"
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no temporary files or folders left


def test_with_features_and_scans_the_copy_is_self_contained(built, tmp_path: Path) -> None:
    out = tmp_path / "full.tgz"
    assert main(["backup", str(built), str(out), "--features", "--scans"]) == 0
    with tarfile.open(out, "r:gz") as tar:
        names = tar.getnames()
    assert "features/features.sqlite" in names and sum(n.startswith("scans/") for n in names) == 14
    assert main(["restore", str(out), str(tmp_path / "copy")]) == 0
    ws = Workspace.open(tmp_path / "copy")
    assert ws.compute_features(workers=1).computed == 0  # every vector came along
    for sid in ws.store.scan_ids("all"):
        path = ws.scan_path(sid)
        assert path.is_relative_to(ws.root) and path.is_file()  # the copy's own scan files
    assert ws.load_scan(ws.store.scan_ids("all")[0]).n_points > 1000
    ws.close()


def test_restore_refuses_a_non_empty_target_and_damaged_archives(built, tmp_path: Path, capsys) -> None:
    archive = tmp_path / "b.tar"
    backup_workspace(built, archive)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    with pytest.raises(WorkspaceError, match="not empty"):
        restore_workspace(archive, busy)
    assert [p.name for p in busy.iterdir()] == ["keep.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(WorkspaceError, match="not empty"):
        restore_workspace(archive, tmp_path / "file")
    assert main(["restore", str(archive), str(busy)]) == 1
    assert "not empty" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert (restore_workspace(archive, empty) / "workspace.json").is_file()  # an empty directory is fine

    def rewrite(name: str, edit) -> Path:
        out = tmp_path / name
        with tarfile.open(archive) as src, tarfile.open(out, "w") as dst:
            for m in src.getmembers():
                data = src.extractfile(m).read()
                m, data = edit(m, data)
                if m is not None:
                    m.size = len(data)
                    dst.addfile(m, io.BytesIO(data))
        return out

    def flip_db(m, data):
        if m.name == DB_FILE:
            data = data[:5000] + bytes([data[5000] ^ 0xFF]) + data[5001:]
        return m, data

    def drop_model(m, data):
        return (None, data) if m.name.startswith("models/") and m.name.endswith(".pt") else (m, data)

    def escape(m, data):
        if m.name == "workspace.json":
            m.name = "../workspace.json"
        return m, data

    def link(m, data):
        if m.name == "workspace.json":
            m.type, m.linkname = tarfile.SYMTYPE, "/etc/passwd"
        return m, data

    cases = {
        "flipped.tar": (flip_db, "does not match the manifest"),
        "dropped.tar": (drop_model, "files missing"),
        "escape.tar": (escape, "unsafe member name"),
        "link.tar": (link, "not a regular file"),
    }
    for name, (edit, why) in cases.items():
        with pytest.raises(WorkspaceError, match=why):
            restore_workspace(rewrite(name, edit), tmp_path / f"out-{name}")
        assert not (tmp_path / f"out-{name}").exists()
    trunc = tmp_path / "trunc.tar"
    trunc.write_bytes(archive.read_bytes()[: archive.stat().st_size // 2])
    with pytest.raises(WorkspaceError):
        restore_workspace(trunc, tmp_path / "out-trunc")
    (tmp_path / "junk.tar").write_bytes(b"not a tar at all" * 100)
    with pytest.raises(WorkspaceError, match="not a readable cpd_viewer backup"):
        restore_workspace(tmp_path / "junk.tar", tmp_path / "out-junk")
    assert not (tmp_path / "out-trunc").exists() and not (tmp_path / "out-junk").exists()
    assert not [p for p in tmp_path.iterdir() if ".restore-" in p.name]


def test_a_backup_while_another_process_writes_labels_is_consistent(tmp_path: Path) -> None:
    root = tmp_path / "live"
    Workspace.init(root, features="cpd").close()
    writer = Child("loop", root / DB_FILE, "w")  # transactions of: a scan, three labels, a flag (+ bulk scans)
    try:
        writer.go()
        seen = [writer.readline() for _ in range(5)]  # it is writing
        assert all(seen)
        archives = []
        for i in range(3):
            archives.append(backup_workspace(root, tmp_path / f"b{i}.tar"))
            writer.readline()
    finally:
        writer.proc.kill()
        writer.proc.wait()
    labels = []
    for i, rep in enumerate(archives):
        dest = restore_workspace(rep.path, tmp_path / f"r{i}")
        with LabelStore(dest / DB_FILE) as s:
            assert s.integrity_check() == "ok"
            loop = [r for r in s.list_scans("all") if r.scan.source == "loop"]
            assert loop and all(len(s.label_history(r.scan.id)) == 3 for r in loop)  # whole transactions only
            assert all(len(s.flag_history(r.scan.id)) == 1 for r in loop)
            assert json.loads((dest / "workspace.json").read_text())["format"] == "cpd_viewer.workspace/1"
            labels.append(s.counts().labelled)
    assert labels == sorted(labels) and labels[-1] > labels[0]  # later snapshots hold more, each a prefix
