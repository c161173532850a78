"""Several annotators in the app (fake websocket browsers): leases keep "next" from serving one
scan to two browsers, a conflict is shown, disagreements form a review queue, the Review tab."""

from __future__ import annotations

import time

import pytest

from .fake_client import FakeClient
from .test_clients import wait_sessions, wait_until


@pytest.fixture
def pair(server, ws):
    from cpd_viewer.gui.app import ViewerApp
    from cpd_viewer.gui.tabs.label import ANNOTATOR_KEY

    app = ViewerApp(server, ws, per_client=True, budget=30_000, storage_timeout_s=2.0)
    a = FakeClient(server.get_port(), storage={ANNOTATOR_KEY: "ana"})
    sa = wait_sessions(app, 1)[0]
    b = FakeClient(server.get_port(), storage={ANNOTATOR_KEY: "bo"})
    wait_sessions(app, 2)
    sb = next(s for s in app.sessions.values() if s is not sa)
    assert sa.annotator == "ana" and sb.annotator == "bo"
    yield app, (a, sa), (b, sb)
    a.close()
    b.close()
    app.close()


def test_next_never_serves_one_scan_to_two_browsers(pair):
    app, (a, sa), (b, sb) = pair
    assert sa.scan_id != sb.scan_id, "both opened on the same scan"
    for c, s in ((a, sa), (b, sb)):
        c.set_value("Filter", "Unlabelled")
        wait_until(lambda s=s: s.browser.filter_dd.value == "Unlabelled", what="filter")
    seen = []
    for i in range(8):
        c, s = ((a, sa), (b, sb))[i % 2]
        before = s.scan_id
        c.trigger("Next scan")
        wait_until(lambda s=s, before=before: s.scan_id != before, what="next")
        assert sa.wait_idle(60) and sb.wait_idle(60)
        seen.append((sa.scan_id, sb.scan_id))
        assert sa.scan_id != sb.scan_id, seen
    # Labelling with auto-advance does not jump onto the other browser's scan either.
    for c, s, other in ((a, sa, sb), (b, sb, sa)):
        sid = s.scan_id
        c.trigger("Label 90°")
        wait_until(lambda s=s, sid=sid: s.scan_id != sid, what="auto-advance")
        assert s.scan_id != other.scan_id


def test_a_different_label_is_a_conflict_and_goes_to_review(pair):
    app, (a, sa), (b, sb) = pair
    store = app.ws.store
    sa.labelling.auto_cb.value = False
    x = sa.scan_id
    a.trigger("Label 90°")
    wait_until(lambda: store.current_label(x) is not None, what="ana's label")
    sb.go_to(x)  # bo opens the same scan by hand
    assert sb.wait_idle(60)
    wait_until(lambda: "ana" in sb.labelling.conflict_md.content, what="bo sees ana's label")
    assert "90°" in sb.labelling.conflict_md.content
    sb.labelling.auto_cb.value = False
    b.trigger("Label 135°")
    wait_until(lambda: store.current_label(x).annotator == "bo", what="bo's label")
    b.wait_for(
        lambda: any(
            n["props"]["title"] == "Conflict" and "ana said 90°" in n["props"]["body"] for n in b.notifications
        ),
        10,
        "the conflict notice",
    )
    wait_until(lambda: "Conflict" in sb.labelling.conflict_md.content, what="the conflict shown")
    assert "you said 135°" in sb.labelling.conflict_md.content and "ana" in sb.labelling.conflict_md.content
    wait_until(lambda: "Conflict" in sa.labelling.conflict_md.content, what="ana sees it too")
    a.set_value("Filter", "Disagreements (review)")
    wait_until(lambda: sa.browser.filter_ids == [x], what="the review queue")
    # The Review tab: agreement and per-annotator statistics.
    a.click("Refresh")
    text = a.markdown_containing("on 1 doubly-labelled scans")
    assert "| ana |" in text and "| bo |" in text and f"#{x}: ana 90° tighten, bo 135° tighten" in text


def test_closing_a_tab_releases_its_scan(pair):
    from cpd_viewer.store import leases

    app, (a, sa), (b, sb) = pair
    x = sa.scan_id
    assert leases.holder_of(app.ws.store, x) == sa.holder
    a.close()
    wait_until(lambda: len(app.sessions) == 1, what="session dropped")
    time.sleep(0.2)
    assert leases.holder_of(app.ws.store, x) is None
