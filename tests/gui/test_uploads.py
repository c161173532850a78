"""Uploads: names cannot escape the workspace, size and scan-count limits, and one message that
names the user's file (never a server path)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from cpd_viewer.gui.uploads import UploadLimits, UploadRefused, check_upload, safe_upload_name, user_message

from .fake_client import FakeClient


def ply_bytes(tmp_path: Path, seed: int = 5) -> bytes:
    from cpd_viewer.io import write_ply
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
    from cpd_viewer.synth.scanner import fastener_rng

    f = make_fastener(fastener_rng(seed, 0), fastener_id=0)
    pts = scan_fastener(f, 90, "tighten", np.random.default_rng(seed), ScannerConfig(scale=0.15)).scan.points
    return write_ply(tmp_path / f"u{seed}.ply", pts).read_bytes()


@pytest.mark.parametrize(
    "name, expected",
    [
        ("scan.ply", "scan.ply"),
        ("../../evil.ply", "evil.ply"),
        ("/etc/cron.d/evil.ply", "evil.ply"),
        ("C:\\Users\\x\\win.ply", "win.ply"),
        ("..\\..\\back.ply", "back.ply"),
        ("..", None),
        ("", None),
        ("...", None),
        (".hidden.ply", "hidden.ply"),
        ("a b;rm -rf.ply", "a_b_rm_-rf.ply"),
        ("nul\x00byte.ply", None),
    ],
)
def test_safe_upload_name(name, expected):
    if expected is None:
        with pytest.raises(UploadRefused):
            safe_upload_name(name)
    else:
        out = safe_upload_name(name)
        assert out == expected and "/" not in out and "\\" not in out and not out.startswith(".")


def test_limits_and_user_messages():
    lim = UploadLimits(max_bytes=1000, max_scans=3)
    check_upload("a.ply", 1000, 2, lim)
    with pytest.raises(UploadRefused, match=r"a\.ply: .* over the upload limit"):
        check_upload("a.ply", 1001, 0, lim)
    with pytest.raises(UploadRefused, match="already holds 3 scans"):
        check_upload("a.ply", 10, 3, lim)
    with pytest.raises(ValueError):
        UploadLimits(max_bytes=0)
    msg = "/work/ws/tmpab12_x/evil.ply: not a PLY file (no 'ply' magic)"
    assert user_message(msg, "../../evil.ply", "evil.ply") == "../../evil.ply: not a PLY file (no 'ply' magic)"
    assert "tmp" not in user_message("C:\\Temp\\tmp1\\x.ply: bad", "x.ply", "x.ply")


@pytest.mark.parametrize("name", ["../../escaped.ply", "/tmp/absolute_escape.ply", "..\\win_escape.ply"])
def test_escaping_names_land_inside_the_workspace(app, tmp_path, name):
    s, ws = app.shared, app.ws
    sid = s.tools.upload(name, ply_bytes(tmp_path))
    assert sid is not None
    stored = (ws.root / ws.store.get_scan(sid).path).resolve()
    assert stored.is_relative_to(ws.root.resolve()) and stored.is_file()
    assert not (ws.root.parent / "escaped.ply").exists() and not Path("/tmp/absolute_escape.ply").exists()


def test_nul_byte_name_is_refused_with_one_message(app, tmp_path):
    n0 = app.ws.store.counts().total
    assert app.shared.tools.upload("bad\x00name.ply", ply_bytes(tmp_path)) is None
    assert app.ws.store.counts().total == n0
    refused = [b for t, b, _ in app.notifications if t == "Upload refused"]
    assert len(refused) == 1 and "NUL" in refused[0] and "bad\\0name.ply" in refused[0]


def test_a_symlink_in_scans_is_not_followed_to_write_outside(app, tmp_path):
    ws = app.ws
    outside = tmp_path / "outside"
    outside.mkdir()
    target = outside / "victim.ply"
    target.write_bytes(b"precious")
    dangling = outside / "dangling.ply"
    scans = ws.root / "scans"
    scans.mkdir(exist_ok=True)
    (scans / "victim.ply").symlink_to(target)
    (scans / "dangling.ply").symlink_to(dangling)
    for name in ("victim.ply", "dangling.ply"):
        sid = app.shared.tools.upload(name, ply_bytes(tmp_path, seed=11 if name == "victim.ply" else 12))
        assert sid is not None
        stored = (ws.root / ws.store.get_scan(sid).path).resolve()
        assert stored.is_relative_to(ws.root.resolve())
    assert target.read_bytes() == b"precious"
    assert not dangling.exists()


def test_size_and_count_limits_refuse_with_the_user_file_name(server, ws, tmp_path):
    from cpd_viewer.gui.app import ViewerApp

    n = ws.store.counts().total
    a = ViewerApp(server, ws, per_client=False, annotator="t", limits=UploadLimits(max_bytes=2000, max_scans=n + 1))
    try:
        s = a.shared
        assert s.wait_idle(60)
        assert s.tools.upload("big_one.ply", ply_bytes(tmp_path)) is None
        assert any(
            t == "Upload refused" and b.startswith("big_one.ply: ") and "limit" in b for t, b, _ in a.notifications
        )
        assert ws.store.counts().total == n
    finally:
        a.close()
    a = ViewerApp(server, ws, per_client=False, annotator="t", limits=UploadLimits(max_scans=n))
    try:
        assert a.shared.tools.upload("one_more.ply", ply_bytes(tmp_path)) is None
        assert any(t == "Upload refused" and "one_more.ply" in b and f"{n} scans" in b for t, b, _ in a.notifications)
        assert ws.store.counts().total == n
    finally:
        a.close()


def test_an_oversized_upload_is_refused_before_its_parts_are_kept(server, ws):
    from cpd_viewer.gui.app import ViewerApp

    a = ViewerApp(server, ws, per_client=True, annotator="t", budget=30_000, limits=UploadLimits(max_bytes=1_000_000))
    c = FakeClient(server.get_port())
    try:
        c.wait_for(lambda: a.sessions, 30, "session")
        s = next(iter(a.sessions.values()))
        assert s.wait_idle(60)
        n0 = ws.store.counts().total
        # Declares 3 MB and sends the first 1 MB of it: refused at the start message.
        transfer = c.upload("Upload scan", "huge_scan.ply", b"x" * 1_000_000, declared_size=3_000_000)
        toast = "upload-" + transfer
        c.wait_for(lambda: toast in c.removed_notifications, 10, "the browser's own upload toast closed")
        refused = c.wait_for(
            lambda: [n for n in c.notifications if n["props"]["title"] == "Upload refused"], 10, "refusal"
        )
        assert len(refused) == 1
        body = refused[0]["props"]["body"]
        assert body.startswith("huge_scan.ply: ") and "over the upload limit" in body and "/" not in body
        assert any(
            ack["transfer_uuid"] == transfer and ack["transferred_bytes"] == ack["total_bytes"] for ack in c.acks
        )
        assert not s.client.gui._current_file_upload_states  # nothing of it kept on the server
        time.sleep(0.5)
        assert ws.store.counts().total == n0
    finally:
        c.close()
        a.close()


def test_a_bad_upload_is_one_message_naming_the_users_file(server, ws):
    from cpd_viewer.gui.app import ViewerApp

    a = ViewerApp(server, ws, per_client=True, annotator="t", budget=30_000)
    c = FakeClient(server.get_port())
    try:
        c.wait_for(lambda: a.sessions, 30, "session")
        assert next(iter(a.sessions.values())).wait_idle(60)
        transfer = c.upload("Upload scan", "../my scan.ply", b"ply\nformat garbage\n")
        toast = "upload-" + transfer
        c.wait_for(lambda: toast in c.removed_notifications, 20, "the browser's own upload toast closed")
        time.sleep(0.5)
        about = [n for n in c.notifications if "scan.ply" in str(n["props"]["body"])]
        assert len(about) == 1, about
        body = about[0]["props"]["body"]
        assert about[0]["props"]["title"] == "Upload failed"
        assert body.startswith("../my scan.ply: ") and "tmp" not in body and str(ws.root) not in body
    finally:
        c.close()
        a.close()
