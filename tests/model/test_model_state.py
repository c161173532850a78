"""The regressors' public state API (what model files and ensembles use), the one settings class
and the one net factory."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import Problem

from cpd_viewer.errors import NotFittedError
from cpd_viewer.model import AngleRegressor, EnsembleRegressor, TrainingSettings, build_net
from cpd_viewer.model.regressor import STATE_KEYS


@pytest.fixture(scope="module")
def fitted(problem: Problem) -> AngleRegressor:
    return AngleRegressor(n_hidden=4, trainer="lbfgs", max_iter=15, seed=1).fit(problem.X, problem.y)


def test_state_dict_round_trip_predicts_the_same(fitted: AngleRegressor, problem: Problem) -> None:
    state = fitted.state_dict()
    assert tuple(state) == STATE_KEYS and state["W1"].shape == (4, 8) and state["W1"].dtype == torch.float64
    state["W1"][0, 0] += 1.0  # a copy: the fitted model is untouched
    assert fitted.state_dict()["W1"][0, 0] != state["W1"][0, 0]
    clone = AngleRegressor(n_hidden=4).load_state_dict(fitted.state_dict())
    np.testing.assert_array_equal(clone.predict(problem.X_test), fitted.predict(problem.X_test))
    np.testing.assert_array_equal(
        clone.predict(problem.X_test, backend="torch"), fitted.predict(problem.X_test, backend="torch")
    )
    assert clone.n_features_in_ == 8 and not hasattr(clone, "history_")  # fitted state only, no fit history


def test_load_state_dict_refuses_inconsistent_tensors(fitted: AngleRegressor) -> None:
    good = fitted.state_dict()
    with pytest.raises(ValueError, match="tensor W1 has shape"):
        AngleRegressor(n_hidden=5).load_state_dict(good)
    with pytest.raises(ValueError, match=r"tensor members.3.W1 has shape \(4, 8\), expected \(4, 9\)"):
        AngleRegressor(n_hidden=4).load_state_dict(good, n_features=9, where="members.3.")
    with pytest.raises(ValueError, match="missing tensor y_std"):
        AngleRegressor(n_hidden=4).load_state_dict({k: v for k, v in good.items() if k != "y_std"})
    with pytest.raises(ValueError, match="unexpected tensor"):
        AngleRegressor(n_hidden=4).load_state_dict({**good, "extra": torch.zeros(1)})
    bad = dict(good, x_std=torch.zeros(8, dtype=torch.float64))
    with pytest.raises(ValueError, match="x_std / y_std must be > 0"):
        AngleRegressor(n_hidden=4).load_state_dict(bad)
    nan = dict(good, b1=torch.full((4,), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN or inf"):
        AngleRegressor(n_hidden=4).load_state_dict(nan)
    with pytest.raises(NotFittedError):
        AngleRegressor().state_dict()


def test_ensemble_state_and_members(problem: Problem) -> None:
    ens = EnsembleRegressor(AngleRegressor(n_hidden=3, trainer="lbfgs", max_iter=10), n_members=3, seed=4)
    ens.fit(problem.X, problem.y)
    state = ens.state_dict()
    assert sorted({k.split(".")[1] for k in state}) == ["0", "1", "2"]
    parts = EnsembleRegressor.member_states(state, 3)
    members = [AngleRegressor(n_hidden=3).load_state_dict(s) for s in parts]
    rebuilt = EnsembleRegressor(n_members=3).set_members(members)
    np.testing.assert_array_equal(rebuilt.predict_members(problem.X_test), ens.predict_members(problem.X_test))
    with pytest.raises(ValueError, match="unexpected tensor"):
        EnsembleRegressor.member_states(state, 2)
    with pytest.raises(ValueError, match="without members"):
        EnsembleRegressor().set_members([])
    with pytest.raises(ValueError, match="not a fitted AngleRegressor"):
        EnsembleRegressor().set_members([members[0], AngleRegressor()])
    other = AngleRegressor(n_hidden=3, trainer="lbfgs", max_iter=5).fit(problem.X[:, :4], problem.y)
    with pytest.raises(ValueError, match="different inputs"):
        EnsembleRegressor().set_members([members[0], other])


def test_training_settings_read_old_names_and_refuse_unknown_ones() -> None:
    s = TrainingSettings.from_json({"hidden": 7, "members": 3, "trainer": "adam"})
    assert (s.n_hidden, s.n_members, s.trainer) == (7, 3, "adam") and s.hidden == 7 and s.members == 3
    assert TrainingSettings.from_json(s.to_json()) == s
    assert TrainingSettings.from_json(None) == TrainingSettings()
    with pytest.raises(ValueError, match="unknown training setting"):
        TrainingSettings.from_json({"n_hiden": 3})
    with pytest.raises(ValueError, match="given twice"):
        TrainingSettings.from_json({"hidden": 3, "n_hidden": 4})
    with pytest.raises(ValueError, match="cv_folds must be >= 2"):
        TrainingSettings(cv_folds=1)
    with pytest.raises(ValueError, match="scalar candidates"):
        TrainingSettings(scalar_candidates=("net", "forest"))
    ev = TrainingSettings.evaluation()
    assert (ev.hidden_units(), ev.n_members) == (10, 1)
    assert ev.regression_json() == {
        "trainer": "lm",
        "hidden": 10,
        "members": 1,
        "max_iter": None,
        "scalar_candidates": ["net", "linear", "isotonic"],
        "inner_folds": 3,
    }
    # n_hidden None: the feature set's default (featuresets), the paper's 10 without one.
    assert TrainingSettings().hidden_units("gap-plus") == 3 and TrainingSettings().hidden_units() == 10
    assert TrainingSettings(n_hidden=6).hidden_units("gap-plus") == 6


def test_build_net_is_the_one_factory() -> None:
    st = TrainingSettings(trainer="lbfgs", n_hidden=4, n_members=1, max_iter=12)
    net = build_net(st, seed=3)
    assert isinstance(net, AngleRegressor) and (net.n_hidden, net.trainer, net.max_iter, net.seed) == (
        4,
        "lbfgs",
        12,
        3,
    )
    ens = build_net(st, seed=3, n_members=2, n_hidden=2)
    assert isinstance(ens, EnsembleRegressor) and ens.n_members == 2 and ens.estimator.n_hidden == 2
    one = build_net(st, seed=0, ensemble=True)
    assert isinstance(one, EnsembleRegressor) and one.n_members == 1


def test_settings_import_no_torch() -> None:
    code = (
        "import sys; import cpd_viewer.model.settings; from cpd_viewer.model import TrainingSettings; "
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "False", out.stderr
