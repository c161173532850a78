"""Ambiguous predictions: a feature value the training set has seen at states far apart.

A regressor maps a feature to one angle even where the feature folds over: the paper's raw-cloud
ICP RMSE rises from 0 to 180 degrees and falls again towards 270 (the clip flattens onto the
block), so an RMSE of 0.48 mm is 135 degrees on one fastener and 250 on another, and the fit
answers either with the same confidence. Nothing is wrong with the scan, so no plausibility
check fires; what is wrong is that the signal does not say. This module measures that per
prediction: the spread of the labels of the query's nearest training scans in the
(standardised) feature space. A spread of more than ``AMBIGUOUS_STATES`` states marks the
prediction *ambiguous*: a flag beside the number, like a failed check or a low-confidence model.

The same neighbours say when a scan is *novel*: farther from every training scan than training
scans are from each other (``NOVEL_FACTOR`` times the 99th percentile of the training set's own
nearest-neighbour distances). A model trained on one fastener type or vehicle and given another
answers confidently and wrongly (CPD trained on WJ-8 and given a hex-flange type: 1.7 states);
the novelty flag is what says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

AMBIGUOUS_STATES = 1.0
"""A prediction whose ``k`` nearest training scans' labels have a standard deviation above this
many states (45 degrees each) is ambiguous: the feature value occurs at states more than two
apart in the training set."""

NEIGHBOURS = 10
"""Training scans consulted per prediction."""

NOVEL_FACTOR = 2.0
"""A query whose nearest training scan is farther than this many times the training set's 99th
percentile nearest-neighbour distance is novel."""

MAX_DIMS = 16
"""Features of more dimensions are projected on their first principal components first (a
nearest-neighbour query in thousands of standardised dimensions measures noise)."""


@dataclass(frozen=True)
class NeighbourCheck:
    """What a query's nearest training scans say about it (arrays of the query's length)."""

    spread_deg: np.ndarray
    """Standard deviation of the ``k`` nearest training scans' labels (degrees)."""
    novelty: np.ndarray
    """Distance to the nearest training scan over the training set's 99th percentile
    nearest-neighbour distance (1: as far as the most isolated training scans)."""

    @property
    def ambiguous(self) -> np.ndarray:
        """Spread above ``AMBIGUOUS_STATES`` states."""
        return ambiguous(self.spread_deg)

    @property
    def novel(self) -> np.ndarray:
        """Novelty above ``NOVEL_FACTOR``."""
        return self.novelty > NOVEL_FACTOR


def _space(Xt: np.ndarray, Xq: np.ndarray, max_dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Both sets standardised by the training set (non-finite values -> its mean), projected on
    its first ``max_dims`` principal components when wider."""
    mu = np.nanmean(np.where(np.isfinite(Xt), Xt, np.nan), axis=0)
    mu = np.where(np.isfinite(mu), mu, 0.0)
    Xt = np.where(np.isfinite(Xt), Xt, mu)
    Xq = np.where(np.isfinite(Xq), Xq, mu)
    sd = Xt.std(axis=0)
    scale = np.where(sd > 1e-12, sd, np.inf)
    Zt, Zq = (Xt - mu) / scale, (Xq - mu) / scale
    if Zt.shape[1] > max_dims:
        _, _, vt = np.linalg.svd(Zt, full_matrices=False)
        basis = vt[:max_dims].T
        Zt, Zq = Zt @ basis, Zq @ basis
    return Zt, Zq


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.maximum((a**2).sum(axis=1)[:, None] + (b**2).sum(axis=1)[None, :] - 2.0 * a @ b.T, 0.0)


def neighbour_check(
    X_train: npt.ArrayLike,
    y_train: npt.ArrayLike,
    X_query: npt.ArrayLike,
    *,
    k: int = NEIGHBOURS,
    max_dims: int = MAX_DIMS,
) -> NeighbourCheck:
    """Label spread and novelty of each query row against the training rows.

    Args:
        X_train: (n, d) training features.
        y_train: (n,) training labels (degrees).
        X_query: (m, d) features to check.
        k: Neighbours per query for the spread (at most n).
        max_dims: Above this many dimensions the features are projected on the training set's
            first ``max_dims`` principal components (a nearest-neighbour query in thousands of
            standardised dimensions measures noise).

    Returns:
        ``NeighbourCheck``; spreads zero and novelty zero when there are fewer than two training
        rows. Features are standardised by the training set's mean and standard deviation (a
        constant feature counts for nothing); non-finite values are taken as the training mean.

    Raises:
        ValueError: The shapes do not agree.
    """
    Xt = np.asarray(X_train, np.float64)
    Xq = np.asarray(X_query, np.float64)
    y = np.asarray(y_train, np.float64).reshape(-1)
    Xt = Xt.reshape(len(Xt), -1) if Xt.ndim != 2 else Xt
    Xq = Xq.reshape(len(Xq), Xt.shape[1] if Xq.size == 0 else -1) if Xq.ndim != 2 else Xq
    if len(Xt) != len(y):
        raise ValueError(f"{len(Xt)} training rows but {len(y)} labels")
    if Xq.shape[1] != Xt.shape[1]:
        raise ValueError(f"query has {Xq.shape[1]} features, training {Xt.shape[1]}")
    if len(Xt) < 2 or len(Xq) == 0:
        return NeighbourCheck(np.zeros(len(Xq)), np.zeros(len(Xq)))
    Zt, Zq = _space(Xt, Xq, max_dims)
    own = np.empty(len(Zt))
    for s in range(0, len(Zt), 512):
        d2 = _sq_dists(Zt[s : s + 512], Zt)
        d2[np.arange(len(d2)), np.arange(s, s + len(d2))] = np.inf
        own[s : s + 512] = np.sqrt(d2.min(axis=1))
    typical = float(np.quantile(own, 0.99))
    kk = int(min(max(k, 1), len(Zt)))
    spread, nearest = np.empty(len(Zq)), np.empty(len(Zq))
    for s in range(0, len(Zq), 512):
        d2 = _sq_dists(Zq[s : s + 512], Zt)
        nn = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
        spread[s : s + 512] = y[nn].std(axis=1)
        nearest[s : s + 512] = np.sqrt(d2.min(axis=1))
    novelty = nearest / typical if typical > 1e-12 else np.where(nearest > 1e-12, np.inf, 0.0)
    return NeighbourCheck(spread, novelty)


def neighbour_label_spread(
    X_train: npt.ArrayLike,
    y_train: npt.ArrayLike,
    X_query: npt.ArrayLike,
    *,
    k: int = NEIGHBOURS,
    max_dims: int = MAX_DIMS,
) -> np.ndarray:
    """The standard deviation (label units) of the labels of each query row's ``k`` nearest
    training rows (``neighbour_check(...).spread_deg``)."""
    return neighbour_check(X_train, y_train, X_query, k=k, max_dims=max_dims).spread_deg


def ambiguous(spread_deg: npt.ArrayLike, *, states: float = AMBIGUOUS_STATES) -> np.ndarray:
    """Which spreads (degrees, ``neighbour_label_spread``) mark a prediction ambiguous."""
    return np.asarray(spread_deg, np.float64) > states * 45.0


__all__ = [
    "AMBIGUOUS_STATES",
    "MAX_DIMS",
    "NEIGHBOURS",
    "NOVEL_FACTOR",
    "NeighbourCheck",
    "ambiguous",
    "neighbour_check",
    "neighbour_label_spread",
]
