"""The workspace model's feature set: gap-plus by default on the WJ-8 template, switchable to the
paper's CPD vector, models bound to the set they were trained on; the app's Model-tab dropdown."""

from __future__ import annotations

import time
from itertools import pairwise

import numpy as np
import pytest

from cpd_viewer.errors import ModelError
from cpd_viewer.workspace import Workspace, WorkspaceError, feature_key


def test_demo_workspace_trains_gap_plus_and_the_gap_closes_with_the_angle(ws):
    assert ws.model_features == "gap-plus"
    ta = ws.training_arrays()
    assert ta.X.shape == (28, 1) and np.isfinite(ta.X).all()  # 2 labelled fasteners x 14 states
    # The arch gap closes as the bolt is tightened: per fastener, monotone in the nominal angle.
    for g in np.unique(ta.groups):
        m = ta.groups == g
        means = [ta.X[m & (ta.y == a), 0].mean() for a in sorted(set(ta.y[m]))]
        assert all(b < a for a, b in pairwise(means)), (g, means)
        assert means[0] > 1.0 and means[-1] < 0.4  # mm: open at 0 deg, about closed at 270 deg
    rec = ws.active_model()
    assert rec is not None and ws.model_feature_set(rec) == "gap-plus"
    assert rec.metrics["cv"]["rmse_states"] < 0.5  # 2 fasteners: train on one, test on the other
    assert ws.load_model().n_features_in_ == 1
    # The CPD vector is cached too (the stage plot, the CSV export).
    sid = int(ta.scan_ids[0])
    assert ws.cpd_features_of(sid).shape == (200,) and ws.features_of(sid).shape == (1,)
    # The unlabelled fastener gets suggestions from the gap model.
    unl = ws.store.scan_ids("unlabelled")
    sug = ws.suggestion(unl[0])
    assert sug is not None and sug.model_version == rec.version and -60 < sug.angle_deg < 330


def test_switching_the_feature_set_binds_models_to_their_set(ws):
    gap_model = ws.active_model()
    assert ws.set_model_features("cpd") is None  # no CPD model yet: no suggestions
    assert ws.active_model() is None and ws.suggestion(ws.store.scan_ids("unlabelled")[0]) is None
    with pytest.raises(ModelError, match="feature set 'gap-plus'"):
        ws.load_model(gap_model.version)
    res = ws.retrain()
    rec = ws.active_model()
    assert rec.version == res.version and ws.model_feature_set(rec) == "cpd"
    assert ws.load_model().n_features_in_ == 200 and res.metrics["feature_set"] == "cpd"
    # Back to gap-plus: the gap model serves again, the CPD one is refused.
    assert ws.set_model_features("gap-plus").version == gap_model.version
    with pytest.raises(ModelError, match="feature set 'cpd'"):
        ws.load_model(res.version)
    assert Workspace.open(ws.root).model_features == "gap-plus"  # written to workspace.json
    with pytest.raises(WorkspaceError, match="unknown feature set"):
        ws.set_model_features("nope")


def test_feature_key_names_the_set_and_the_code():
    assert feature_key("abc", "cpd") == "abc"
    k = feature_key("abc", "gap-plus")
    assert k.startswith("abc/gap-plus/") and len(k.rsplit("/", 1)[1]) == 16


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
