"""Scalar-baseline regressors: known answers, and the selection uses only training data."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.evaluation.methods import RegressionSettings
from cpd_viewer.evaluation.regressors import IsotonicRegressor, LinearRegressor, SelectedRegressor, pava


def test_pava_known_answer():
    np.testing.assert_allclose(pava(np.array([1.0, 3.0, 2.0, 4.0])), [1.0, 2.5, 2.5, 4.0])
    np.testing.assert_allclose(pava(np.array([3.0, 2.0, 1.0])), [2.0, 2.0, 2.0])
    y = np.random.default_rng(0).normal(size=200).cumsum()
    assert np.all(np.diff(pava(y)) >= -1e-12)


def test_linear_and_isotonic_fit_monotone_data(rng):
    x = rng.uniform(0, 2.5, 300)
    y = 270 - 108 * x  # the gap: 2.5 mm at 0 deg, 0 at 270
    np.testing.assert_allclose(LinearRegressor().fit(x[:, None], y).predict(x[:, None]), y, atol=1e-9)
    iso = IsotonicRegressor().fit(x[:, None], y)
    assert iso.sign_ == -1.0
    np.testing.assert_allclose(iso.predict(x[:, None]), y, atol=1e-9)
    assert iso.predict(np.array([[10.0]]))[0] == pytest.approx(y.min())  # constant beyond the ends


def test_selected_regressor_prefers_the_right_model_on_inner_cv(rng):
    groups = np.repeat(np.arange(8), 20)
    x = rng.uniform(0, 1, 160)
    y_step = np.where(x > 0.5, 270.0, 0.0) + rng.normal(0, 1, 160)  # monotone, not linear
    sel = SelectedRegressor(RegressionSettings(scalar_candidates=("linear", "isotonic")), seed=0)
    sel.fit(x[:, None], y_step, groups=groups)
    assert sel.chosen_ == "isotonic" and sel.cv_rmse_deg_["isotonic"] < sel.cv_rmse_deg_["linear"]
    y_lin = 100 * x + rng.normal(0, 1, 160)
    sel = SelectedRegressor(RegressionSettings(scalar_candidates=("linear", "isotonic")), seed=0)
    assert sel.fit(x[:, None], y_lin, groups=groups).chosen_ == "linear"
    assert set(sel.info()) == {"chosen", "inner_cv_rmse_deg"}


def test_selected_regressor_net_candidate_runs(rng):
    groups = np.repeat(np.arange(6), 14)
    x = rng.uniform(0, 2.5, 84)
    y = 270 - 108 * x
    sel = SelectedRegressor(RegressionSettings(), seed=0).fit(x[:, None], y, groups=groups)
    assert set(sel.cv_rmse_deg_) == {"net", "linear", "isotonic"}
    assert np.sqrt(np.mean((sel.predict(x[:, None]) - y) ** 2)) < 10
