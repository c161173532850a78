"""The app's reference-relative feature sets: mark a fastener's reference, relative estimates
say so; the Model tab's learning curve and how many more fasteners to label."""

from __future__ import annotations

import time


def wait(s, timeout=60):
    assert s.wait_idle(timeout), "worker did not finish"


def test_mark_a_reference_then_train_relative(app):
    s, ws = app.shared, app.ws
    wait(s)
    unlabelled = next(r.scan.id for r in ws.store.list_scans("unlabelled"))
    s.go_to(unlabelled)
    s.labelling.reference_btn.value = True  # its state is unknown: refused, with the reason
    assert any(t == "No reference" for t, _, _ in app.notifications)
    # the labelled 0-degree tightening scans become their fasteners' references
    refs = {}
    for r in ws.store.list_scans("labelled"):
        lab = ws.store.current_label(r.scan.id)
        if lab.angle_deg == 0 and lab.direction == "tighten" and r.scan.fastener_id not in refs:
            refs[r.scan.fastener_id] = r.scan.id
    assert len(refs) == 2
    for sid in refs.values():
        s.go_to(sid)
        s.labelling.reference_btn.value = True
        assert "(this scan)" in s.labelling.reference_md.content
    s.model.set_feature_set("rel-top")
    assert ws.model_features == "rel-top"
    s.model.retrain_btn.value = True
    app.training.future.result(timeout=300)
    t0 = time.monotonic()
    while app.training.running and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    s.model.refresh_models()
    sid = next(r.scan.id for r in ws.store.list_scans("labelled") if r.scan.fastener_id in refs)
    s.go_to(sid)
    wait(s)
    s.labelling.refresh_suggestion()
    assert "relative to reference" in s.labelling.suggest_md.content
    # a fastener without a reference gets no estimate, and the reason
    other = next(r.scan.id for r in ws.store.list_scans("all") if r.scan.fastener_id not in refs)
    s.go_to(other)
    wait(s)
    s.labelling.refresh_suggestion()
    md = s.labelling.suggest_md.content
    assert "no suggestion" in md and "no reference" in md
    assert "mark one" in s.labelling.reference_md.content
    # the learning curve of that retrain, and how many more fasteners
    assert "labelled fasteners" in s.model.learning_md.content
    assert "states" in s.model.learning_md.content
