"""Learning from few labelled fasteners: the net's validation sees every fastener, the scalar
regressors fall back on the physics prior, ridge on its strongest penalty."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.model.estimator import MIN_VALIDATION_GROUPS, _split


def _two_fasteners(rng, slope=-120.0, n_rep=3):
    """A feature that falls with the angle (like the bolt top), per fastener an offset."""
    angles = np.tile(np.repeat(np.arange(0, 271, 45.0), n_rep), 2)
    groups = np.repeat(["a", "b"], 7 * n_rep)
    offset = np.where(groups == "a", 0.0, 0.4)
    x = angles / slope + offset + rng.normal(0, 0.005, len(angles))
    return x[:, None], angles, groups


def test_with_few_fasteners_every_fastener_trains_and_validates(rng):
    groups = np.repeat(["a", "b", "c"], 14)
    tr, val = _split(len(groups), groups, 0.2, rng)
    assert set(groups[tr]) == {"a", "b", "c"} and set(groups[val]) == {"a", "b", "c"}
    assert len(val) == 9 and not set(tr) & set(val)
    # with enough fasteners the validation part is whole fasteners, unseen in training
    g5 = np.repeat(list("abcdef"), 14)
    assert len(set(g5)) >= MIN_VALIDATION_GROUPS
    tr, val = _split(len(g5), g5, 0.2, rng)
    assert not set(g5[tr]) & set(g5[val])


def test_the_net_with_two_fasteners_trains_past_the_first_iterations(rng):
    from cpd_viewer.model.regressor import AngleRegressor

    X, y, g = _two_fasteners(rng)
    net = AngleRegressor(n_hidden=3, seed=0).fit(X, y, groups=g)
    assert net.metrics_["n_iter"] > 5 and net.metrics_["n_val_groups"] == 2
    assert np.sqrt(np.mean((net.predict(X) - y) ** 2)) < 45.0


def test_prior_line_with_one_fastener_and_data_winning_with_many(rng):
    from cpd_viewer.evaluation.regressors import PriorLinearRegressor, SelectedRegressor
    from cpd_viewer.model.settings import TrainingSettings

    # one fastener whose feature moves at 0.8x the physical rate: the data alone says -150 deg/unit
    angles = np.repeat(np.arange(0, 271, 45.0), 2)
    x = angles / -150.0
    sel = SelectedRegressor(TrainingSettings.evaluation(), seed=0).set_prior(-120.0, 0.05)
    sel.fit(x[:, None], angles, groups=np.zeros(len(x)))
    assert sel.chosen_ == "prior"
    assert -150.0 < sel.model_.coef_ < -120.0  # the MAP slope: between the data and the prior
    tight = PriorLinearRegressor(-120.0, 0.01).fit(x[:, None], angles)
    assert tight.coef_ == pytest.approx(-120.0, rel=0.02)  # a tight prior holds
    # many points on a clear line: the data moves a weak prior
    weak = PriorLinearRegressor(-120.0, 0.5).fit(np.repeat(x, 20)[:, None], np.repeat(angles, 20))
    assert weak.coef_ == pytest.approx(-150.0, rel=0.1)


def test_selection_with_two_fasteners_uses_leave_one_out(rng):
    from cpd_viewer.evaluation.regressors import SelectedRegressor
    from cpd_viewer.model.settings import TrainingSettings

    X, y, g = _two_fasteners(rng)
    sel = SelectedRegressor(TrainingSettings.evaluation(scalar_candidates=("linear", "isotonic")), seed=0)
    sel.set_prior(-120.0, 0.05).fit(X, y, groups=g)
    assert set(sel.cv_rmse_deg_) == {"linear", "isotonic", "prior"} and sel.uncertainty_deg_ is not None


def test_ridge_with_one_fastener_takes_its_strongest_penalty(rng):
    from cpd_viewer.evaluation.regressors import RidgeCV

    X = rng.normal(size=(14, 30))
    y = rng.normal(size=14)
    r = RidgeCV().fit(X, y, groups=np.zeros(14))
    assert r.alpha_ == max(r.alphas) and r.uncertainty_deg_ is None
    r2 = RidgeCV().fit(X, y, groups=np.repeat([0, 1], 7))
    assert r2.uncertainty_deg_ is not None


def test_fasteners_for_a_target():
    from cpd_viewer.evaluation.learning import fasteners_for

    curve = {
        "points": {"1": {"rmse_states_mean": 0.5}, "2": {"rmse_states_mean": 0.35}, "5": {"rmse_states_mean": 0.25}}
    }
    assert fasteners_for(curve, 0.4) == {"n": 2, "how": "measured"}
    ext = fasteners_for(curve, 0.2)
    assert ext["how"] == "extrapolated" and ext["n"] > 5
    assert fasteners_for({"points": {"1": {"rmse_states_mean": 0.5}, "2": {"rmse_states_mean": 0.6}}}, 0.1)["n"] is None
