"""Splits are fastener-disjoint and differ between repetitions; metrics have known answers."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.evaluation import Protocol, compute_metrics
from cpd_viewer.evaluation.metrics import angle_to_state, angle_to_travel_mm, state_to_angle
from cpd_viewer.evaluation.splits import grouped_holdout_splits, grouped_kfold, leave_one_group_out


def _groups(n_fasteners=50, per=70):
    return np.repeat([f"f{i:03d}" for i in range(n_fasteners)], per)


def test_holdout_is_fastener_disjoint_and_repetitions_differ():
    g = _groups()
    splits = grouped_holdout_splits(g, n_test_groups=5, repetitions=10, seed=0)
    assert len(splits) == 10
    test_sets = []
    for tr, te in splits:
        assert len(set(g[tr]) & set(g[te])) == 0
        assert len(set(g[te])) == 5 and len(set(g[tr])) == 45
        assert len(tr) + len(te) == len(g) and len(np.intersect1d(tr, te)) == 0
        test_sets.append(frozenset(g[te]))
    assert len(set(test_sets)) == 10  # every repetition a different choice
    again = grouped_holdout_splits(g, n_test_groups=5, repetitions=10, seed=0)
    assert all((a[1] == b[1]).all() for a, b in zip(splits, again, strict=True))  # deterministic
    other = grouped_holdout_splits(g, n_test_groups=5, repetitions=10, seed=1)
    assert {frozenset(g[te]) for _, te in other} != set(test_sets)


def test_lofo_and_kfold_cover_every_fastener_once():
    g = _groups(7, 3)
    for splits in (leave_one_group_out(g), grouped_kfold(g, 3, seed=0)):
        seen = []
        for tr, te in splits:
            assert not set(g[tr]) & set(g[te])
            seen.extend(te.tolist())
        assert sorted(seen) == list(range(len(g)))
    assert len(leave_one_group_out(g)) == 7


def test_protocol_builds_the_named_split():
    g = _groups(6, 2)
    assert len(Protocol(split="lofo").splits(g)) == 6
    assert len(Protocol(split="holdout", n_test_fasteners=2, repetitions=4).splits(g)) == 4
    assert len(Protocol(split="kfold", k_folds=3).splits(g)) == 3
    with pytest.raises(ValueError):
        Protocol(split="random")
    with pytest.raises(ValueError, match="n_test_groups"):
        Protocol(n_test_fasteners=6).splits(g)


def test_metrics_known_answers():
    t = np.array([0, 45, 90, 135, 180, 225, 270], float)
    m = compute_metrics(t, t + 45.0, pitch_mm=3.0)
    assert m.rmse_deg == pytest.approx(45.0)
    assert m.rmse_states == pytest.approx(1.0)  # states = deg / 45
    assert m.rmse_mm == pytest.approx(3.0 * 45 / 360)  # mm = pitch * deg / 360
    assert m.bias_deg == pytest.approx(45.0) and m.within_half_state == 0.0
    m = compute_metrics(t, t + np.array([9, -9, 9, -9, 9, -9, 0.0]), pitch_mm=2.0)
    assert m.rmse_deg == pytest.approx(np.sqrt(6 * 81 / 7))
    assert m.rmse_mm == pytest.approx(2.0 * m.rmse_deg / 360)
    assert m.within_half_state == 1.0
    np.testing.assert_allclose(angle_to_state(t), np.arange(1, 8))
    np.testing.assert_allclose(state_to_angle(np.arange(1, 8)), t)
    assert angle_to_travel_mm(270, 3.0) == pytest.approx(2.25)
    assert compute_metrics([], []).n == 0
