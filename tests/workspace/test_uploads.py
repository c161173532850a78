"""Uploaded file names cannot escape the workspace: one line of error or a safe name inside scans/."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from gui.fastener import make_scan, make_template

from cpd_viewer.io import write_ply
from cpd_viewer.workspace import Workspace, WorkspaceError, safe_upload_name


@pytest.fixture
def ws(tmp_path: Path):
    make_template(tmp_path / "tpl")
    w = Workspace.init(tmp_path / "w", template=tmp_path / "tpl", features="cpd")
    yield w
    w.close()


@pytest.fixture
def ply(tmp_path: Path) -> bytes:
    write_ply(tmp_path / "src.ply", make_scan(90, seed=4, step=2.0))
    return (tmp_path / "src.ply").read_bytes()


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file() or p.is_symlink()}


@pytest.mark.parametrize(
    "name, stored",
    [
        ("../x.ply", "x.ply"),
        ("../../../../tmp/x.ply", "x.ply"),
        ("/etc/x.ply", "x.ply"),
        ("..\\..\\x.ply", "x.ply"),
        ("C:\\Users\\ann\\x.PLY", "x.ply"),
        ("scans/../../x.ply", "x.ply"),
        (".hidden.ply", "hidden.ply"),
        ("weird name?.ply", "weird_name.ply"),
        ("..ply", "upload.ply"),
    ],
)
def test_escaping_names_land_inside_scans(ws, ply, tmp_path: Path, name: str, stored: str) -> None:
    outside = _files(tmp_path) - _files(ws.root)
    res = ws.import_upload(name, ply)
    assert len(res.added) == 1 and not res.errors
    s = ws.store.get_scan(res.added[0])
    assert s.path == f"scans/{stored}" and (ws.root / s.path).is_file()
    assert _files(tmp_path) - _files(ws.root) == outside  # nothing new outside the workspace
    assert not [p for p in ws.root.iterdir() if p.name.startswith(".upload-")]  # the temporary folder is gone


@pytest.mark.parametrize(
    "name, why",
    [
        ("x\x00.ply", "NUL byte"),
        ("", "no file name"),
        ("  ", "no file name"),
        ("..", "no file name"),
        ("dir/", "no file name"),
        ("notes.txt.exe", "not a scan file"),
        ("noext", "not a scan file"),
    ],
)
def test_bad_names_are_one_line_errors(ws, ply, name: str, why: str) -> None:
    with pytest.raises(WorkspaceError, match=why) as err:
        ws.import_upload(name, ply)
    assert "\n" not in str(err.value) and ws.store.counts().total == 0


def test_very_long_names_are_cut(ws, ply) -> None:
    res = ws.import_upload("a" * 5000 + ".ply", ply)
    s = ws.store.get_scan(res.added[0])
    assert len(Path(s.path).name) <= 130 and s.path.endswith(".ply")
    with pytest.raises(WorkspaceError) as err:
        ws.import_upload("b" * 5000 + "\x00.ply", ply)
    assert len(str(err.value)) < 200


def test_a_symlink_in_scans_is_never_written_through(ws, ply, tmp_path: Path) -> None:
    target = tmp_path / "outside.ply"
    target.write_bytes(b"not yours")
    os.symlink(target, ws.scans_dir / "x.ply")
    os.symlink(tmp_path / "dangling.ply", ws.scans_dir / "y.ply")
    r1 = ws.import_upload("x.ply", ply)
    assert target.read_bytes() == b"not yours"
    p1 = ws.root / ws.store.get_scan(r1.added[0]).path
    assert p1.parent == ws.scans_dir and not p1.is_symlink() and p1.name.startswith("x-")
    write_ply(tmp_path / "other.ply", make_scan(180, seed=5, step=2.0))
    r2 = ws.import_upload("y.ply", (tmp_path / "other.ply").read_bytes())
    p2 = ws.root / ws.store.get_scan(r2.added[0]).path
    assert not (tmp_path / "dangling.ply").exists() and not p2.is_symlink() and p2.parent == ws.scans_dir


def test_size_limit_and_errors_name_the_users_file(ws, ply) -> None:
    with pytest.raises(WorkspaceError, match=r"upload x.ply: .* more than the limit of 100 bytes"):
        ws.import_upload("x.ply", ply, max_bytes=100)
    assert ws.import_upload("x.ply", ply, max_bytes=len(ply)).added
    res = ws.import_upload("broken.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n")
    assert len(res.errors) == 1 and res.errors[0].startswith("broken.ply:") and ".upload-" not in res.errors[0]


def test_safe_upload_name_unit() -> None:
    assert safe_upload_name("f03_scan 2.PCD") == "f03_scan_2.pcd"
    assert safe_upload_name("../../f03.npz") == "f03.npz"
