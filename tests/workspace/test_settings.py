"""workspace.json: old files keep loading (the one TrainingSettings class), feature-set names and
descriptions come from cpd_viewer.featuresets."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cpd_viewer import featuresets
from cpd_viewer.config import PipelineConfig, config_to_dict
from cpd_viewer.workspace import FEATURE_SET_INFO, HIDDEN_UNITS, TrainingSettings, Workspace, WorkspaceError
from cpd_viewer.workspace.settings import read_settings


def _write(root: Path, training: dict, **extra) -> None:
    root.mkdir()
    data = {
        "format": "cpd_viewer.workspace/1",
        "name": "old",
        "template": None,
        "pipeline": config_to_dict(PipelineConfig()),
        "training": training,
        "template_fingerprint": None,
        **extra,
    }
    (root / "workspace.json").write_text(json.dumps(data))


def test_a_workspace_json_of_the_previous_release_loads(tmp_path: Path) -> None:
    # Exactly what the previous Settings.to_json wrote (asdict of the old TrainingSettings).
    _write(
        tmp_path / "w",
        {
            "n_members": 3,
            "cv_members": 1,
            "cv_folds": 4,
            "trainer": "lbfgs",
            "n_hidden": None,
            "max_iter": 50,
            "seed": 2,
        },
        model_features="cpd-plus",
    )
    ws = Workspace.open(tmp_path / "w")
    t = ws.settings.training
    assert (t.n_members, t.cv_folds, t.trainer, t.n_hidden, t.max_iter, t.seed) == (3, 4, "lbfgs", None, 50, 2)
    assert t.hidden_units(ws.model_features) == HIDDEN_UNITS["cpd-plus"] == 3
    ws.set_model_features("cpd")  # rewrites workspace.json with every field of the one class
    data = json.loads((ws.root / "workspace.json").read_text())
    assert data["training"]["n_members"] == 3 and data["training"]["inner_folds"] == 3
    assert read_settings(ws.root).training == t
    ws.close()


def test_old_field_names_and_a_missing_feature_set(tmp_path: Path) -> None:
    _write(tmp_path / "w", {"hidden": 6, "members": 2})  # the evaluation's former names
    s = read_settings(tmp_path / "w")
    assert (s.training.n_hidden, s.training.n_members) == (6, 2)
    assert s.model_features == "cpd"  # written before the setting existed: a CPD workspace
    _write(tmp_path / "bad", {"n_membres": 2})
    with pytest.raises(WorkspaceError, match=r"workspace.json: unknown training setting\(s\) n_membres"):
        read_settings(tmp_path / "bad")


def test_feature_set_info_is_derived_from_featuresets() -> None:
    assert (
        list(FEATURE_SET_INFO)
        == list(featuresets.WORKSPACE_FEATURE_SETS)
        == ["gap-plus", "rel-top", "rel-gap", "cpd", "cpd-plus"]
    )
    computed = set(featuresets.FEATURE_SETS) | set(featuresets.RELATIVE_BASE)  # relative: from their base set
    assert set(featuresets.WORKSPACE_FEATURE_SETS) <= computed
    assert set(featuresets.RELATIVE_BASE.values()) <= set(featuresets.FEATURE_SETS)
    assert set(featuresets.FEATURE_SET_INFOS) == computed
    assert {n for n, i in featuresets.FEATURE_SET_INFOS.items() if i.workspace} == set(FEATURE_SET_INFO)
    for name, text in FEATURE_SET_INFO.items():
        assert text == featuresets.describe(name) and HIDDEN_UNITS[name] == featuresets.hidden_units(name)
    assert HIDDEN_UNITS == {"gap-plus": 3, "rel-top": 3, "rel-gap": 3, "cpd": 10, "cpd-plus": 3}
    assert TrainingSettings().hidden_units("cpd") == 10
    with pytest.raises(featuresets.FeatureSetError, match="unknown feature set"):
        featuresets.describe("nope")
