"""The app's Model tab and the workspace's feature set: the feature-set dropdown, the arch-gap
calibration plot (the workspace side: ``tests/workspace/test_feature_sets.py``)."""

from __future__ import annotations

import time

import numpy as np


def test_model_tab_feature_set_dropdown(app):
    s, ws = app.shared, app.ws
    assert s.model.features_dd.value == "gap-plus" and "gap-plus" in s.model.features_md.content
    assert s.labelling.suggestion is not None or ws.store.current_label(s.scan_id) is not None
    s.model.features_dd.value = "cpd"
    assert ws.model_features == "cpd" and ws.active_model() is None
    assert "No model for feature set **cpd**" in s.model.model_md.content
    assert any(t == "Feature set" for t, _, _ in app.notifications)
    assert all(o.split(" · ")[1] == "gap-plus" for o in s.model.model_dd.options)
    # Using the gap-plus model under 'cpd' is refused with a notification, not a crash.
    s.model.model_dd.value = s.model.model_dd.options[0]
    s.model.use_model_btn.value = True
    assert any(t == "Cannot use that model" for t, _, _ in app.notifications)
    s.model.retrain_btn.value = True
    app.training.future.result(timeout=180)
    t0 = time.monotonic()
    while app.training.running and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    rec = ws.active_model()
    assert rec is not None and ws.model_feature_set(rec) == "cpd"
    assert f"v{rec.version}" in s.model.model_md.content and s.model.model_dd.options[0].split(" · ")[1] == "cpd"
    s.model.features_dd.value = "gap-plus"
    assert ws.model_feature_set(ws.active_model()) == "gap-plus"


def test_arch_gap_calibration_plot(app):
    s, ws = app.shared, app.ws
    s.model.gap_btn.value = True
    assert s.model.gap_plot is not None
    traces = s.model.gap_plot.figure.data
    assert len(traces) == 2  # one per labelled fastener
    ys = np.concatenate([np.asarray(t.y, float) for t in traces])
    y, gap, _ = ws.labelled_feature_values("gap-plus")
    assert len(ys) == len(y) == 28 and np.allclose(np.sort(ys), np.sort(gap))
    # Under 'cpd' nothing is cached for new labels yet, but the existing gap values still show.
    s.model.features_dd.value = "cpd"
    s.model.gap_btn.value = True
    assert len(s.model.gap_plot.figure.data) == 2


def test_arch_gap_calibration_measures_missing_values_in_the_background(app):
    s, ws = app.shared, app.ws
    # Drop the cached gap-plus values of the labelled scans (as after a code update).
    shas = [ws.store.get_scan(i).sha256 for i in ws.store.scan_ids("labelled")]
    for sha in shas:
        ws.cache.discard(sha, ws.feature_key)
    assert not len(ws.labelled_feature_values("gap-plus")[0])
    s.model.gap_btn.value = True
    assert s.model._gap_job is not None
    s.model._gap_job.join(timeout=300)
    assert s.model.gap_plot is not None and sum(len(t.y) for t in s.model.gap_plot.figure.data) == len(shas)
