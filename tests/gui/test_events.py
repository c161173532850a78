"""The events interface: sessions announce shared writes on a bus, the app fans them out; the
dependency runs one way (sessions and panels never import or hold the app)."""

from __future__ import annotations

from cpd_viewer.gui.events import EventBus, EventKind


def test_bus_calls_every_listener_and_survives_a_failing_one():
    bus = EventBus()
    got: list[tuple[str, int | None]] = []

    def bad(e):
        raise RuntimeError("boom")

    bus.subscribe(bad)
    off = bus.subscribe(lambda e: got.append((e.kind.value, e.source)))
    bus.emit(EventKind.LABELS, source=3)
    assert got == [("labels", 3)]
    off()
    bus.emit(EventKind.MODEL)
    assert got == [("labels", 3)]
    assert [e.kind for e in bus.emitted] == [EventKind.LABELS, EventKind.MODEL]


def test_session_and_tabs_do_not_depend_on_the_app():
    import ast
    from pathlib import Path

    import cpd_viewer.gui as gui

    root = Path(gui.__file__).parent
    files = [root / n for n in ("session.py", "context.py", "training.py", "events.py", "auth.py", "uploads.py")]
    files += sorted((root / "tabs").glob("*.py"))
    for f in files:
        tree = ast.parse(f.read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert "cpd_viewer.gui.app" not in imported, f.name
        assert "ViewerApp" not in f.read_text(), f.name


def test_a_label_emits_one_event_and_refreshes_every_session(app):
    s = app.shared
    other = app.open_session(None)  # a second server-wide session stands in for another browser
    try:
        assert s.wait_idle(60) and other.wait_idle(60)
        n0 = len(app.events.emitted)
        unl = app.ws.store.counts().unlabelled
        s.labelling.auto_cb.value = False
        s.label(90)
        kinds = [e.kind for e in app.events.emitted[n0:]]
        assert kinds == [EventKind.LABELS]
        assert app.events.emitted[-1].source == s.id
        assert f"{unl - 1} to go" in other.browser.counts_md.content
    finally:
        other.close()


def test_training_announces_progress_and_the_new_model(app):
    s = app.shared
    n0 = len(app.events.emitted)
    s.model.retrain_btn.value = True
    app.training.future.result(timeout=120)
    kinds = [e.kind for e in app.events.emitted[n0:]]
    assert EventKind.TRAINING in kinds and EventKind.MODEL in kinds
    assert kinds.index(EventKind.MODEL) > kinds.index(EventKind.TRAINING)
