"""The workspace model's feature set: gap-plus by default on the WJ-8 template, switchable to the
paper's CPD vector, models bound to the set they were trained on."""

from __future__ import annotations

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
