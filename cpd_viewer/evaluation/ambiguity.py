"""Ambiguous predictions: a feature value the training set has seen at states far apart.

A regressor maps a feature to one angle even where the feature folds over: the paper's raw-cloud
ICP RMSE rises from 0 to 180 degrees and falls again towards 270 (the clip flattens onto the
block), so an RMSE of 0.48 mm is 135 degrees on one fastener and 250 on another, and the fit
answers either with the same confidence. Nothing is wrong with the scan, so no plausibility
check fires; what is wrong is that the signal does not say. This module measures that per
prediction: the spread of the labels of the query's nearest training scans in the
(standardised) feature space. A spread of more than ``AMBIGUOUS_STATES`` states marks the
prediction *ambiguous*: a flag beside the number, like a failed check or a low-confidence model.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

AMBIGUOUS_STATES = 1.0
"""A prediction whose ``k`` nearest training scans' labels have a standard deviation above this
many states (45 degrees each) is ambiguous: the feature value occurs at states more than two
apart in the training set."""

NEIGHBOURS = 10
"""Training scans consulted per prediction."""

MAX_DIMS = 16
"""Features of more dimensions are projected on their first principal components first (a
nearest-neighbour query in thousands of standardised dimensions measures noise)."""


def neighbour_label_spread(
    X_train: npt.ArrayLike,
    y_train: npt.ArrayLike,
    X_query: npt.ArrayLike,
    *,
    k: int = NEIGHBOURS,
    max_dims: int = MAX_DIMS,
) -> np.ndarray:
    """The standard deviation (label units) of the labels of each query row's ``k`` nearest
    training rows.

    Args:
        X_train: (n, d) training features.
        y_train: (n,) training labels (degrees).
        X_query: (m, d) features to check.
        k: Neighbours per query (at most n).
        max_dims: Above this many dimensions the features are projected on the training set's
            first ``max_dims`` principal components.

    Returns:
        (m,) spreads; all zero when there are fewer than two training rows. Features are
        standardised by the training set's mean and standard deviation (a constant feature
        counts for nothing); non-finite values are treated as the training mean.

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
        return np.zeros(len(Xq))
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
    kk = int(min(max(k, 1), len(Zt)))
    out = np.empty(len(Zq))
    tt = (Zt**2).sum(axis=1)
    for s in range(0, len(Zq), 512):
        q = Zq[s : s + 512]
        d2 = (q**2).sum(axis=1)[:, None] + tt[None, :] - 2.0 * q @ Zt.T
        nn = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
        out[s : s + 512] = y[nn].std(axis=1)
    return out


def ambiguous(spread_deg: npt.ArrayLike, *, states: float = AMBIGUOUS_STATES) -> np.ndarray:
    """Which spreads (degrees, ``neighbour_label_spread``) mark a prediction ambiguous."""
    return np.asarray(spread_deg, np.float64) > states * 45.0


__all__ = ["AMBIGUOUS_STATES", "MAX_DIMS", "NEIGHBOURS", "ambiguous", "neighbour_label_spread"]
