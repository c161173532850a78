"""Ambiguous predictions: a folded feature is flagged where it folds, a monotonic one nowhere."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.evaluation.ambiguity import ambiguous, neighbour_check


def neighbour_label_spread(X_train, y_train, X_query, **kw):
    return neighbour_check(X_train, y_train, X_query, **kw).spread_deg


ANGLES = np.arange(0, 271, 45, dtype=float)


def _folded(angle):
    """An ICP-RMSE-like feature: rises to 180 degrees, falls again, 270 lands on 135 (0.495 mm)."""
    a = np.asarray(angle, float)
    return np.where(a <= 180, 0.3 + 0.26 * a / 180, 0.56 - 0.065 * (a - 180) / 90)


def test_a_folded_feature_is_ambiguous_where_it_folds_and_not_elsewhere():
    rng = np.random.default_rng(0)
    y = np.repeat(ANGLES, 20)
    X = _folded(y)[:, None] + rng.normal(0, 0.005, (len(y), 1))
    q_angles = np.array([0.0, 45.0, 135.0, 270.0])
    spread = neighbour_label_spread(X, y, _folded(q_angles)[:, None])
    flags = ambiguous(spread)
    # 0 and 45 degrees: no other state has these values; 135 and 270 share 0.495 mm.
    assert not flags[0] and not flags[1]
    assert flags[2] and flags[3]
    assert spread[2] > 45.0


def test_a_monotonic_feature_is_never_ambiguous():
    rng = np.random.default_rng(1)
    y = np.repeat(ANGLES, 20)
    X = np.c_[y / 120 + rng.normal(0, 0.05, len(y)), rng.normal(0, 1, len(y))]
    q = np.c_[ANGLES / 120, np.zeros(len(ANGLES))]
    spread = neighbour_label_spread(X, y, q)
    assert not ambiguous(spread).any()
    assert spread.max() < 30.0


def test_high_dimensional_features_are_projected_and_still_separate():
    rng = np.random.default_rng(2)
    y = np.repeat(ANGLES, 10)
    direction = rng.normal(size=500)
    X = np.outer(y, direction) / 270 + rng.normal(0, 0.05, (len(y), 500))
    spread = neighbour_label_spread(X, y, np.outer([90.0], direction) / 270)
    assert spread[0] < 45.0
    # the same data with every label shuffled is ambiguous everywhere
    y_shuffled = rng.permutation(y)
    assert ambiguous(neighbour_label_spread(X, y_shuffled, X[:20])).mean() > 0.8


def test_edge_cases():
    assert neighbour_label_spread(np.ones((1, 2)), [0.0], np.ones((3, 2))).tolist() == [0.0, 0.0, 0.0]
    assert neighbour_label_spread(np.ones((5, 2)), np.arange(5.0), np.ones((0, 2))).shape == (0,)
    # a constant feature and a NaN in the query do not break it
    s = neighbour_label_spread(np.c_[np.ones(6), np.arange(6.0)], np.arange(6.0) * 45, [[1.0, np.nan]], k=3)
    assert np.isfinite(s).all()
    with pytest.raises(ValueError, match="labels"):
        neighbour_label_spread(np.ones((4, 1)), np.ones(3), np.ones((1, 1)))
    with pytest.raises(ValueError, match="features"):
        neighbour_label_spread(np.ones((4, 1)), np.ones(4), np.ones((1, 2)))


def test_a_scan_unlike_every_training_scan_is_novel():
    rng = np.random.default_rng(3)
    y = np.repeat(ANGLES, 20)
    X = np.c_[y / 120 + rng.normal(0, 0.05, len(y)), rng.normal(0, 0.05, len(y))]
    inside = np.c_[ANGLES / 120, np.zeros(len(ANGLES))]
    other_type = inside + [0.0, 1.0]  # the same angles on a fastener whose second feature is offset
    chk = neighbour_check(X, y, np.r_[inside, other_type])
    assert not chk.novel[: len(ANGLES)].any()
    assert chk.novel[len(ANGLES) :].all()
    assert chk.novelty[len(ANGLES) :].min() > 4.0
    # a training scan itself is not novel
    assert not neighbour_check(X, y, X).novel.any()
