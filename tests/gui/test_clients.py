"""Per-client paths with fake websocket browsers: own sessions, hotkeys, shared counts, concurrency."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from .fake_client import FakeClient


def wait_sessions(app, n, timeout=30):
    t0 = time.monotonic()
    while len(app.sessions) < n and time.monotonic() - t0 < timeout:
        time.sleep(0.05)
    assert len(app.sessions) >= n, f"{len(app.sessions)} sessions, expected {n}"
    for s in app.sessions.values():
        assert s.wait_idle(60)
    return list(app.sessions.values())


def wait_until(pred, timeout=20.0, what="condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out: {what}")


@pytest.fixture
def two_clients(client_app, server):
    a = FakeClient(server.get_port())
    b = FakeClient(server.get_port())
    sa, sb = wait_sessions(client_app, 2)
    if sa.client.client_id != min(s.client.client_id for s in (sa, sb)):
        sa, sb = sb, sa
    yield client_app, (a, sa), (b, sb)
    a.close()
    b.close()


def test_each_browser_gets_its_own_session_and_scene(two_clients):
    app, (a, sa), (b, sb) = two_clients
    assert sa is not sb and sa.client is not None and sb.client is not None
    # Per-client GUI arrived at each fake browser.
    a.element("k (normals)")
    b.element("k (normals)")
    a.wait_for(lambda: "/scan/rod/points" in a.scene, what="rod cloud at A")
    # A changes its k slider: only A's session re-runs.
    a.set_value("k (normals)", 30)
    wait_until(lambda: sa.result is not None and sa.result.config.normals.k == 30, what="A re-ran with k=30")
    assert sa.wait_idle(30)
    assert sb.cfg.normals.k != 30
    # A moves to another scan; B stays.
    b_scan = sb.scan_id
    a.set_value("Go", "Next ▶")
    wait_until(lambda: sa.scan_id != b_scan, what="A moved on")
    assert sb.scan_id == b_scan
    # Layer toggles are per client.
    a.set_value("Rod points", False)
    wait_until(lambda: sa.layers.layer_visible["rod"] is False, what="A hid the rod")
    assert sb.layers.layer_visible["rod"] is True


def test_label_in_one_browser_updates_the_others_counts(two_clients):
    app, (a, sa), (b, sb) = two_clients
    store = app.ws.store
    n0 = store.counts().labelled
    b.markdown_containing(f"**{n0} / ")
    a.set_value("Filter", "Unlabelled")
    wait_until(lambda: sa.browser.filter_dd.value == "Unlabelled", what="filter")
    sid = sa.scan_id
    a.set_value("Angle (°)", "90")
    wait_until(lambda: store.current_label(sid) is not None, what="label written")
    b.markdown_containing(f"**{n0 + 1} / ")  # B's counts refreshed
    lab = store.current_label(sid)
    assert lab.angle_deg == 90 and lab.annotator == "tester"


def test_hotkeys_label_next_and_undo(two_clients):
    app, (a, sa), _ = two_clients
    store = app.ws.store
    a.set_value("Filter", "Unlabelled")
    wait_until(lambda: sa.browser.filter_dd.value == "Unlabelled", what="filter")
    sid = sa.scan_id
    a.trigger("Label 135°")  # hotkey "3"
    wait_until(lambda: store.current_label(sid) is not None, what="hotkey label")
    assert store.current_label(sid).angle_deg == 135
    wait_until(lambda: sa.scan_id != sid, what="auto-advance")
    a.trigger("Undo last action")  # hotkey Z
    wait_until(lambda: store.current_label(sid) is None, what="undo")
    wait_until(lambda: sa.scan_id == sid, what="back to the undone scan")
    a.trigger("Toggle tighten / loosen")
    wait_until(lambda: sa.labelling.direction_dd.value == "loosen", what="direction toggled")
    here = sa.scan_id
    a.trigger("Next scan")
    wait_until(lambda: sa.scan_id != here, what="next")
    a.trigger("Previous scan")
    wait_until(lambda: sa.scan_id == here, what="previous")
    a.trigger("Next most useful scan")
    wait_until(lambda: sa.scan_id != here, what="next most useful")
    shown = sa.scan_id
    a.trigger("Toggle unsure")
    wait_until(lambda: sa.labelling.unsure_cb.value is True, what="unsure toggled")
    assert "unsure" in store.current_flags(shown)


def test_notifications_go_to_the_acting_browser(two_clients):
    app, (a, sa), (b, sb) = two_clients
    a.click("Undo last action")  # nothing to undo
    a.wait_for(lambda: any(n["props"]["title"] == "Nothing to undo" for n in a.notifications), what="notice at A")
    time.sleep(0.3)
    assert not any(n["props"]["title"] == "Nothing to undo" for n in b.notifications)


def test_scene_click_picks_a_point(two_clients):
    app, (a, sa), _ = two_clients
    a.set_value("Click mode", "Point coordinates")
    wait_until(lambda: sa.tools.pick_dd.value == "Point coordinates", what="pick mode")
    pts, _ = sa.ctx.shown["rod"]
    target_scan = pts[len(pts) // 3]
    # A world-frame ray from above through the target.
    T = sa.T_world_scan
    target_world = T[:3, :3] @ target_scan + T[:3, 3]
    origin = target_world + np.array([0.0, 0.0, 300.0])
    a.scene_click(origin, target_world - origin)
    wait_until(lambda: len(sa.tools.picks) == 1, what="pick")
    assert np.linalg.norm(sa.tools.picks[0] - target_scan) < 5.0
    a.markdown_containing("scan frame")


def test_exports_download_to_the_browser(two_clients):
    app, (a, sa), _ = two_clients
    a.click("Export labels + features (CSV)")
    a.wait_for(lambda: any(f.endswith(".csv") for f in a.downloads), what="csv download")


def test_two_browsers_labelling_interleaved_lose_nothing(two_clients):
    """Both label different scans as fast as they can, interleaved; every event is in the store."""
    app, (a, sa), (b, sb) = two_clients
    store = app.ws.store
    for c, s in ((a, sa), (b, sb)):
        c.set_value("Auto-advance", False)
        wait_until(lambda s=s: s.labelling.auto_cb.value is False, what="auto-advance off")
    ids = store.scan_ids("all")
    before = {i: len(store.label_history(i)) for i in ids}
    plan_a = ids[0::2][:6]
    plan_b = ids[1::2][:6]
    angles = (0, 45, 90, 135, 180, 225, 270)

    def run(c: FakeClient, s, plan, offset):
        for k, sid in enumerate(plan):
            c.set_value("Jump to (id or name)", str(sid))
            wait_until(lambda sid=sid: s.browser.jump_text.value == str(sid), what="jump text")
            c.click("Jump")
            wait_until(lambda sid=sid: s.scan_id == sid, what=f"at scan {sid}")
            c.set_value("Angle (°)", str(angles[(k + offset) % 7]))
            wait_until(
                lambda sid=sid, k=k: (
                    store.current_label(sid) is not None
                    and store.current_label(sid).angle_deg == angles[(k + offset) % 7]
                ),
                what=f"label {sid}",
            )

    ta = threading.Thread(target=run, args=(a, sa, plan_a, 0))
    tb = threading.Thread(target=run, args=(b, sb, plan_b, 3))
    ta.start(), tb.start()
    ta.join(120), tb.join(120)
    for k, sid in enumerate(plan_a):
        assert store.current_label(sid).angle_deg == angles[k % 7]
        assert len(store.label_history(sid)) == before[sid] + 1
    for k, sid in enumerate(plan_b):
        assert store.current_label(sid).angle_deg == angles[(k + 3) % 7]
        assert len(store.label_history(sid)) == before[sid] + 1
    assert store.integrity_check() == "ok"


def test_same_scan_from_two_browsers_keeps_both_events(two_clients):
    app, (a, sa), (b, sb) = two_clients
    store = app.ws.store
    sid = store.scan_ids("all")[5]
    for c, s in ((a, sa), (b, sb)):
        c.set_value("Auto-advance", False)
        c.set_value("Jump to (id or name)", str(sid))
        wait_until(lambda s=s: s.browser.jump_text.value == str(sid), what="jump text")
        c.click("Jump")
        wait_until(lambda s=s: s.scan_id == sid, what="jumped")
    n0 = len(store.label_history(sid))
    a.set_value("Angle (°)", "45")
    b.set_value("Angle (°)", "90")
    wait_until(lambda: len(store.label_history(sid)) == n0 + 2, what="both labels")
    # A's undo must not retract B's later label.
    last = store.current_label(sid)
    a.click("Undo last action")
    time.sleep(0.5)
    if last.angle_deg == 90:  # B's was last: A's undo is refused, B's label stands
        assert store.current_label(sid).angle_deg == 90


def test_disconnect_drops_the_session(client_app, server):
    c = FakeClient(server.get_port())
    wait_sessions(client_app, 1)
    c.close()
    wait_until(lambda: not client_app.sessions, what="session dropped")
