"""The model-level error bound from a regressor's own fastener-grouped cross-validation
(``evaluation.error_bound``): known answers, and a folded signal that per-scan checks cannot
see is flagged while a clean one is not."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.evaluation.ambiguity import neighbour_check
from cpd_viewer.evaluation.error_bound import bound_message, model_error_bound_deg, worst_error_bound_deg
from cpd_viewer.evaluation.regressors import RidgeCV, SelectedRegressor
from cpd_viewer.model.settings import TrainingSettings

ANGLES = np.array([0, 45, 90, 135, 180, 225, 270], float)


def test_robson_whitlock_of_the_per_fastener_maxima():
    e = [1.0, 10.0, 5.0, 30.0, 50.0, 2.0, np.nan]
    g = ["a", "a", "b", "b", "c", "c", "c"]
    # maxima a 10, b 30, c 50 (the NaN is ignored): 2 * 50 - 30
    assert worst_error_bound_deg(e, g) == pytest.approx(70.0)
    assert worst_error_bound_deg([3.0, 4.0], ["a", "a"]) is None  # one fastener: nothing to extrapolate
    assert worst_error_bound_deg([np.nan], ["a"]) is None
    assert worst_error_bound_deg([5.0, 5.0], ["a", "b"]) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="2 errors but 1 groups"):
        worst_error_bound_deg([1.0, 2.0], ["a"])
    assert "3.0 states" in bound_message(135.0)


def _fasteners(
    n: int, rng: np.random.Generator, folded: dict[int, tuple[float, float]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A scalar feature = angle + noise; on a ``folded`` fastener ``f: (angle, shift)`` the scans at
    that angle read ``shift`` degrees higher (its clip looks like another state)."""
    X, y, g = [], [], []
    for f in range(n):
        for a in ANGLES:
            for _ in range(2):
                fa, shift = folded.get(f, (None, 0.0))
                x = a + rng.normal(0, 6.0) + (shift if a == fa else 0.0)
                X.append([x])
                y.append(a)
                g.append(f"f{f:02d}")
    return np.array(X), np.array(y), np.array(g)


def test_a_fastener_dependent_fold_makes_the_model_unbounded_and_a_clean_feature_does_not():
    rng = np.random.default_rng(3)
    st = TrainingSettings().evaluation()
    X, y, g = _fasteners(20, rng, folded={4: (45, 180.0), 11: (45, 180.0)})
    folded = SelectedRegressor(st, seed=0).fit(X, y, groups=g)
    b = model_error_bound_deg(folded)
    assert b is not None and b > 90.0  # 45 read as 225 on two training fasteners: 4 states off
    # A new fastener whose 135 degree scan reads like everybody's 270: its neighbours in the
    # training set all say 270 and it is not unusual, so the per-scan checks cannot see it;
    # only the model's bound flags it.
    Xt, yt, _ = _fasteners(1, np.random.default_rng(9), folded={0: (135, 140.0)})
    i = int(np.flatnonzero(yt == 135)[0])
    chk = neighbour_check(X, y, Xt[i : i + 1])
    assert abs(float(folded.predict(Xt[i : i + 1])[0]) - 135.0) > 90.0
    assert not chk.ambiguous[0] and not chk.novel[0]

    X, y, g = _fasteners(20, rng, folded={})
    clean = SelectedRegressor(st, seed=0).fit(X, y, groups=g)
    b = model_error_bound_deg(clean)
    assert b is not None and b < 45.0
    ridge = RidgeCV(seed=0).fit(X, y, groups=g)
    assert ridge.cv_abs_errors_deg_ is not None and len(ridge.cv_abs_errors_deg_) == len(y)
    assert model_error_bound_deg(ridge) < 45.0
    one = SelectedRegressor(st, seed=0).fit(X[g == "f00"], y[g == "f00"], groups=g[g == "f00"])
    assert model_error_bound_deg(one) is None  # no inner CV with one fastener
