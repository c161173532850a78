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


class NeighbourIndex:
    """The training set, standardised (and projected when wide), ready for ``check``.

    Args:
        X_train: (n, d) training features.
        y_train: (n,) training labels (degrees).
        k: Neighbours per query for the spread (at most n).
        max_dims: Above this many dimensions the features are projected on the training set's
            first ``max_dims`` principal components (a nearest-neighbour query in thousands of
            standardised dimensions measures noise).

    Features are standardised by the training set's mean and standard deviation (a constant
    feature counts for nothing); non-finite values are taken as the training mean.

    Raises:
        ValueError: The shapes do not agree.
    """

    def __init__(self, X_train: npt.ArrayLike, y_train: npt.ArrayLike, *, k: int = NEIGHBOURS,
                 max_dims: int = MAX_DIMS) -> None:  # fmt: skip
        Xt = np.asarray(X_train, np.float64)
        Xt = Xt.reshape(len(Xt), -1) if Xt.ndim != 2 else Xt
        y = np.asarray(y_train, np.float64).reshape(-1)
        if len(Xt) != len(y):
            raise ValueError(f"{len(Xt)} training rows but {len(y)} labels")
        self.n_features = int(Xt.shape[1])
        self.y = y
        self.k = int(min(max(k, 1), max(len(y), 1)))
        mu = np.nanmean(np.where(np.isfinite(Xt), Xt, np.nan), axis=0) if len(Xt) else np.zeros(self.n_features)
        self.mu = np.where(np.isfinite(mu), mu, 0.0)
        Xt = np.where(np.isfinite(Xt), Xt, self.mu)
        sd = Xt.std(axis=0) if len(Xt) else np.ones(self.n_features)
        self.scale = np.where(sd > 1e-12, sd, np.inf)
        self.basis: np.ndarray | None = None
        Zt = (Xt - self.mu) / self.scale
        if Zt.shape[1] > max_dims and len(Zt) >= 2:
            _, _, vt = np.linalg.svd(Zt, full_matrices=False)
            self.basis = vt[:max_dims].T
            Zt = Zt @ self.basis
        self.Z = Zt
        own = np.empty(len(Zt))
        for s in range(0, len(Zt), 512):
            d2 = _sq_dists(Zt[s : s + 512], Zt)
            d2[np.arange(len(d2)), np.arange(s, s + len(d2))] = np.inf
            own[s : s + 512] = np.sqrt(d2.min(axis=1)) if len(Zt) >= 2 else 0.0
        self.typical = float(np.quantile(own, 0.99)) if len(own) >= 2 else 0.0

    def _project(self, X: np.ndarray) -> np.ndarray:
        Z = (np.where(np.isfinite(X), X, self.mu) - self.mu) / self.scale
        return Z if self.basis is None else Z @ self.basis

    def check(self, X_query: npt.ArrayLike) -> NeighbourCheck:
        """Label spread and novelty of each query row (``NeighbourCheck``); zeros when the
        training set has fewer than two rows.

        Raises:
            ValueError: The query has another number of features.
        """
        Xq = np.asarray(X_query, np.float64)
        Xq = Xq.reshape(len(Xq), self.n_features if Xq.size == 0 else -1) if Xq.ndim != 2 else Xq
        if Xq.shape[1] != self.n_features:
            raise ValueError(f"query has {Xq.shape[1]} features, training {self.n_features}")
        if len(self.y) < 2 or len(Xq) == 0:
            return NeighbourCheck(np.zeros(len(Xq)), np.zeros(len(Xq)))
        Zq = self._project(Xq)
        spread, nearest = np.empty(len(Zq)), np.empty(len(Zq))
        for s in range(0, len(Zq), 512):
            d2 = _sq_dists(Zq[s : s + 512], self.Z)
            nn = np.argpartition(d2, self.k - 1, axis=1)[:, : self.k]
            spread[s : s + 512] = self.y[nn].std(axis=1)
            nearest[s : s + 512] = np.sqrt(d2.min(axis=1))
        t = self.typical
        novelty = nearest / t if t > 1e-12 else np.where(nearest > 1e-12, np.inf, 0.0)
        return NeighbourCheck(spread, novelty)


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
    """Label spread and novelty of each query row against the training rows
    (``NeighbourIndex(X_train, y_train, k=k, max_dims=max_dims).check(X_query)``).

    Raises:
        ValueError: The shapes do not agree.
    """
    return NeighbourIndex(X_train, y_train, k=k, max_dims=max_dims).check(X_query)


def flag_messages(chk: NeighbourCheck, i: int = 0) -> tuple[str, ...]:
    """The flags of query ``i`` as a reader sees them (empty when neither applies)."""
    out = []
    if chk.ambiguous[i]:
        out.append(
            f"ambiguous: training scans with features like this one differ by {chk.spread_deg[i] / 45:.1f} states"
        )
    if chk.novel[i]:
        out.append(f"novel: unlike every training scan ({chk.novelty[i]:.1f}x the usual distance)")
    return tuple(out)


def ambiguous(spread_deg: npt.ArrayLike, *, states: float = AMBIGUOUS_STATES) -> np.ndarray:
    """Which spreads (degrees, ``NeighbourCheck.spread_deg``) mark a prediction ambiguous."""
    return np.asarray(spread_deg, np.float64) > states * 45.0


__all__ = [
    "AMBIGUOUS_STATES",
    "MAX_DIMS",
    "NEIGHBOURS",
    "NOVEL_FACTOR",
    "NeighbourCheck",
    "NeighbourIndex",
    "ambiguous",
    "flag_messages",
    "neighbour_check",
]
