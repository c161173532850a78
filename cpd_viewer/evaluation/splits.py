"""Fastener-grouped splits: a fastener's scans are all train or all test, never both.

The paper's protocol: 45 train / 5 test fasteners, 10 repetitions, each a different random
choice of test fasteners (``grouped_holdout_splits``). Small sets: leave one fastener out, or
grouped k-fold.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import numpy.typing as npt

Split = tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]


def _groups(groups: Sequence | npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    g = np.asarray(groups)
    if g.ndim != 1 or len(g) == 0:
        raise ValueError("groups must be a non-empty 1-D sequence (one fastener id per sample)")
    uniq = np.unique(g)
    return g, uniq


def grouped_holdout_splits(
    groups: Sequence | npt.ArrayLike, *, n_test_groups: int = 5, repetitions: int = 10, seed: int = 0
) -> list[Split]:
    """``repetitions`` random (train, test) index splits with ``n_test_groups`` test fasteners each.

    Repetitions use different random test sets (distinct where the number of groups allows).
    """
    g, uniq = _groups(groups)
    if not 1 <= n_test_groups < len(uniq):
        raise ValueError(f"n_test_groups must be in 1..{len(uniq) - 1} for {len(uniq)} fasteners, got {n_test_groups}")
    rng = np.random.default_rng(seed)
    seen: set[tuple] = set()
    splits: list[Split] = []
    attempts = 0
    while len(splits) < repetitions:
        test_groups = tuple(sorted(rng.choice(uniq, n_test_groups, replace=False).tolist()))
        attempts += 1
        if test_groups in seen and attempts < 100 * repetitions:
            continue
        seen.add(test_groups)
        is_test = np.isin(g, test_groups)
        splits.append((np.flatnonzero(~is_test), np.flatnonzero(is_test)))
    return splits


def leave_one_group_out(groups: Sequence | npt.ArrayLike) -> list[Split]:
    """One split per fastener: that fastener is the test set."""
    g, uniq = _groups(groups)
    if len(uniq) < 2:
        raise ValueError("leave-one-fastener-out needs at least 2 fasteners")
    return [(np.flatnonzero(g != u), np.flatnonzero(g == u)) for u in uniq]


def grouped_kfold(groups: Sequence | npt.ArrayLike, n_splits: int = 5, *, seed: int = 0) -> list[Split]:
    """k folds of whole fasteners (shuffled by ``seed``, sizes as even as possible)."""
    g, uniq = _groups(groups)
    n_splits = min(n_splits, len(uniq))
    if n_splits < 2:
        raise ValueError("grouped k-fold needs at least 2 fasteners")
    order = np.random.default_rng(seed).permutation(uniq)
    folds = np.array_split(order, n_splits)
    return [(np.flatnonzero(~np.isin(g, f)), np.flatnonzero(np.isin(g, f))) for f in folds]


def iter_splits(kind: str, groups, **kw) -> Iterator[Split]:
    """'holdout' | 'lofo' | 'kfold' by name (the CLI's --split)."""
    if kind == "holdout":
        yield from grouped_holdout_splits(groups, **kw)
    elif kind == "lofo":
        yield from leave_one_group_out(groups)
    elif kind == "kfold":
        yield from grouped_kfold(groups, **kw)
    else:
        raise ValueError(f"unknown split {kind!r}: use holdout, lofo or kfold")
