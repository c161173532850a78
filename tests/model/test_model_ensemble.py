"""EnsembleRegressor: mean and spread of seeded members; the spread grows off the training data."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Problem, rmse

from cpd_viewer.errors import NotFittedError
from cpd_viewer.model import AngleRegressor, EnsembleRegressor, TrainInfo


@pytest.fixture(scope="module")
def ensemble(problem: Problem) -> EnsembleRegressor:
    return EnsembleRegressor(AngleRegressor(max_iter=40), n_members=5, seed=1).fit(
        problem.X, problem.y, groups=problem.groups
    )


def test_std_is_larger_out_of_distribution(ensemble: EnsembleRegressor, problem: Problem) -> None:
    _, std_in = ensemble.predict_with_uncertainty(problem.X_test)
    rng = np.random.default_rng(11)
    X_ood = rng.normal(size=problem.X_test.shape) * 4.0 + 3.0  # far outside N(0, 1)
    _, std_out = ensemble.predict_with_uncertainty(X_ood)
    assert np.median(std_out) > 3 * np.median(std_in), (np.median(std_in), np.median(std_out))
    # and it ranks scans: most OOD scans are above the in-distribution 90th percentile
    assert np.mean(std_out > np.percentile(std_in, 90)) > 0.7


def test_mean_accuracy_and_members(ensemble: EnsembleRegressor, problem: Problem) -> None:
    members = ensemble.predict_members(problem.X_test)
    assert members.shape == (len(problem.X_test), 5)
    mean, std = ensemble.predict_with_uncertainty(problem.X_test)
    np.testing.assert_allclose(mean, members.mean(axis=1))
    np.testing.assert_allclose(std, members.std(axis=1, ddof=1))
    np.testing.assert_allclose(ensemble.predict(problem.X_test), mean)
    assert rmse(mean, problem.y_test) < 3.0
    for m, member in enumerate(ensemble.members_):  # stacked numpy path = each member's own predict
        np.testing.assert_allclose(members[:, m], member.predict(problem.X_test), rtol=1e-12, atol=1e-9)
    assert len({m.seed for m in ensemble.members_}) == 5
    # each member validated on its own unseen fasteners
    assert len({tuple(np.unique(problem.groups[m.val_index_])) for m in ensemble.members_}) > 1


def test_uncertainty_units(ensemble: EnsembleRegressor, problem: Problem) -> None:
    mean, std = ensemble.predict_with_uncertainty(problem.X_test)
    s_mean, s_std = ensemble.predict_with_uncertainty(problem.X_test, unit="state")
    np.testing.assert_allclose(s_mean, 1 + mean / 45)
    np.testing.assert_allclose(s_std, std / 45)
    mm_mean, mm_std = ensemble.predict_with_uncertainty(problem.X_test, unit="mm", pitch_mm=3.0)
    np.testing.assert_allclose(mm_mean, 3.0 * mean / 360)
    np.testing.assert_allclose(mm_std, 3.0 * std / 360)
    np.testing.assert_allclose(ensemble.predict_state(problem.X_test), s_mean)
    one_mean, one_std = ensemble.predict_with_uncertainty(problem.X_test[0])
    assert isinstance(one_mean, float) and one_std == pytest.approx(std[0])
    with pytest.raises(ValueError, match="pitch_mm"):
        ensemble.predict_with_uncertainty(problem.X_test, unit="mm")


def test_bootstrap_by_groups_and_determinism(problem: Problem) -> None:
    kw = {"n_members": 3, "bootstrap": True, "seed": 4}
    a = EnsembleRegressor(AngleRegressor(max_iter=10), **kw).fit(problem.X, problem.y, groups=problem.groups)
    b = EnsembleRegressor(AngleRegressor(max_iter=10), **kw).fit(problem.X, problem.y, groups=problem.groups)
    np.testing.assert_array_equal(a.predict_members(problem.X_test), b.predict_members(problem.X_test))
    for m in a.members_:  # bootstrap counts became weights; no duplicate straddles the split
        assert m.metrics_["n_train"] + m.metrics_["n_val"] <= len(problem.X)
    c = EnsembleRegressor(AngleRegressor(max_iter=10), **{**kw, "seed": 5}).fit(
        problem.X, problem.y, groups=problem.groups
    )
    assert np.abs(a.predict(problem.X_test) - c.predict(problem.X_test)).max() > 1e-3


def test_callback_sees_members(problem: Problem) -> None:
    seen: list[TrainInfo] = []
    EnsembleRegressor(AngleRegressor(max_iter=3), n_members=2).fit(problem.X, problem.y, callback=seen.append)
    assert {i.member for i in seen} == {0, 1} and all(i.n_members == 2 for i in seen)
    assert seen[-1].progress == pytest.approx(1.0) or seen[-1].progress <= 1.0
    assert seen[0].progress < 0.5 < seen[-1].progress


def test_ensemble_not_fitted_and_params() -> None:
    ens = EnsembleRegressor(AngleRegressor(n_hidden=4), n_members=3)
    with pytest.raises(NotFittedError):
        ens.predict_with_uncertainty(np.zeros((1, 3)))
    params = ens.get_params()
    assert params["n_members"] == 3 and params["estimator__n_hidden"] == 4
    ens.set_params(estimator__n_hidden=6, n_members=2)
    assert ens.estimator.n_hidden == 6 and ens.n_members == 2
