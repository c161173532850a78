"""The evaluation's regressors and the one place that makes them (``net_regressor``,
``scalar_regressor``, ``ridge_regressor``: ``factory(settings, seed) -> unfitted regressor``).

Nets come from ``cpd_viewer.model.build_net`` with the shared ``TrainingSettings``; this module
imports nothing of ``methods`` (methods import their factories from here).

Regressors for low-dimensional baseline features (ICP RMSE, gap mm ...), sklearn-style.

The paper maps every method to a state with the same kind of model. A 10-unit sigmoid net on a
1-D input can fit a monotone curve, but it can also over- or under-fit one; so scalar baselines
get :class:`SelectedRegressor`: the net, a linear fit and a monotone (isotonic) fit are each
scored by an inner fastener-grouped cross-validation *on the training fasteners only*, and the
best is refitted on the whole training set. The test fasteners never influence the choice, so the
baselines get their best fair chance and the comparison with CPD stays honest.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.evaluation.splits import grouped_kfold
from cpd_viewer.model.settings import TrainingSettings, build_net


def _xy(X: npt.ArrayLike, y: npt.ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    Xa = np.asarray(X, dtype=np.float64)
    if Xa.ndim == 1:
        Xa = Xa[:, None]
    if Xa.ndim != 2 or not np.isfinite(Xa).all():
        raise ValueError(f"X must be a finite (N, d) array, got shape {Xa.shape}")
    if y is None:
        return Xa, None
    ya = np.asarray(y, dtype=np.float64)
    if ya.shape != (len(Xa),):
        raise ValueError(f"y must have shape ({len(Xa)},), got {ya.shape}")
    return Xa, ya


class LinearRegressor:
    """Ordinary least squares ``y = X w + b`` on standardised features."""

    def fit(self, X: npt.ArrayLike, y: npt.ArrayLike, *, groups: npt.ArrayLike | None = None) -> LinearRegressor:
        """Fit; ``groups`` is accepted and ignored. Returns self."""
        Xa, ya = _xy(X, y)
        assert ya is not None
        self.mean_ = Xa.mean(axis=0)
        self.std_ = np.where(Xa.std(axis=0) > 0, Xa.std(axis=0), 1.0)
        A = np.column_stack([(Xa - self.mean_) / self.std_, np.ones(len(Xa))])
        self.coef_, *_ = np.linalg.lstsq(A, ya, rcond=None)
        return self

    def predict(self, X: npt.ArrayLike) -> np.ndarray:
        """(N,) degrees."""
        Xa, _ = _xy(X)
        return ((Xa - self.mean_) / self.std_) @ self.coef_[:-1] + self.coef_[-1]


def pava(y: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Pool-adjacent-violators: the non-decreasing least-squares fit of ``y`` (in its order)."""
    n = len(y)
    w = np.ones(n) if w is None else np.asarray(w, dtype=np.float64)
    vals, wts, sizes = [], [], []
    for i in range(n):
        vals.append(float(y[i]))
        wts.append(float(w[i]))
        sizes.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            v2, w2, s2 = vals.pop(), wts.pop(), sizes.pop()
            v1, w1, s1 = vals.pop(), wts.pop(), sizes.pop()
            ww = w1 + w2
            vals.append((v1 * w1 + v2 * w2) / ww)
            wts.append(ww)
            sizes.append(s1 + s2)
    return np.repeat(vals, sizes)


class IsotonicRegressor:
    """Monotone fit of y on the first feature (direction from the training correlation),
    linear interpolation between fitted points, constant beyond the ends."""

    def fit(self, X: npt.ArrayLike, y: npt.ArrayLike, *, groups: npt.ArrayLike | None = None) -> IsotonicRegressor:
        """Fit; ``groups`` is accepted and ignored. Returns self."""
        Xa, ya = _xy(X, y)
        assert ya is not None
        x = Xa[:, 0]
        self.sign_ = 1.0 if np.corrcoef(x, ya)[0, 1] >= 0 or np.std(x) == 0 else -1.0
        order = np.argsort(self.sign_ * x, kind="stable")
        xs, fit = self.sign_ * x[order], pava(ya[order])
        # one knot per distinct x (mean fitted value), so np.interp sees increasing abscissae
        ux, inv = np.unique(xs, return_inverse=True)
        self.x_ = ux
        self.y_ = np.bincount(inv, weights=fit) / np.bincount(inv)
        return self

    def predict(self, X: npt.ArrayLike) -> np.ndarray:
        """(N,) degrees."""
        Xa, _ = _xy(X)
        return np.interp(self.sign_ * Xa[:, 0], self.x_, self.y_)


class PriorLinearRegressor:
    """A straight line on the first feature whose slope has a physical prior: the MAP fit of
    ``y = a + b x`` with ``b ~ N(slope, (spread * slope)^2)`` and a flat prior on ``a``.

    The prior comes from the thread pitch: 270 degrees of bolt angle are pitch x 0.75 mm of bolt
    travel, and a feature that moves with the travel (the bolt top: 1 mm per mm; the arch gap:
    about 1/1.1 mm per mm) has slope ``360 / pitch`` degrees per mm of travel. With one or two
    labelled fasteners the data alone fits that fastener's own lever ratio or free shape; the
    prior keeps the slope near physics until many fasteners disagree with it.

    Args:
        slope: Prior slope (degrees per unit of the feature).
        spread: Prior standard deviation as a fraction of ``|slope|``.
    """

    def __init__(self, slope: float, spread: float = 0.25) -> None:
        self.slope = float(slope)
        self.spread = float(spread)

    def fit(self, X: npt.ArrayLike, y: npt.ArrayLike, *, groups: npt.ArrayLike | None = None) -> PriorLinearRegressor:
        """Fit; ``groups`` is accepted and ignored. Returns self."""
        Xa, ya = _xy(X, y)
        assert ya is not None
        x = Xa[:, 0]
        xm, ym = float(x.mean()), float(ya.mean())
        sxx = float(((x - xm) ** 2).sum())
        sxy = float(((x - xm) * (ya - ym)).sum())
        # residual variance of the unconstrained line (at least a quarter state: the labels are states)
        b_ols = sxy / sxx if sxx > 0 else self.slope
        res = ya - ym - b_ols * (x - xm)
        sigma2 = max(float((res**2).sum()) / max(len(x) - 2, 1), (45.0 / 4) ** 2)
        tau2 = (self.spread * abs(self.slope)) ** 2
        self.coef_ = (sxy / sigma2 + self.slope / tau2) / (sxx / sigma2 + 1.0 / tau2)
        self.intercept_ = ym - self.coef_ * xm
        return self

    def predict(self, X: npt.ArrayLike) -> np.ndarray:
        """(N,) degrees."""
        Xa, _ = _xy(X)
        return self.intercept_ + self.coef_ * Xa[:, 0]


def _candidate(name: str, settings: TrainingSettings, seed: int, prior: tuple[float, float] | None = None) -> Any:
    if name == "linear":
        return LinearRegressor()
    if name == "isotonic":
        return IsotonicRegressor()
    if name == "prior":
        assert prior is not None
        return PriorLinearRegressor(*prior)
    return net_regressor(settings, seed)


class SelectedRegressor:
    """The best of ``settings.scalar_candidates`` by inner grouped CV on the training set.

    Args:
        settings: ``TrainingSettings`` (candidates, inner folds, the net's trainer / size).
        seed: Seeds the inner folds and the net.

    Fitted attributes: ``chosen_`` (candidate name), ``cv_rmse_deg_`` (candidate -> inner-CV
    RMSE, degrees), ``cv_abs_errors_deg_`` and ``cv_groups_`` (the chosen candidate's out-of-fold
    absolute errors on the training scans and their fasteners; None without an inner CV),
    ``model_`` (the chosen candidate refitted on all training samples).
    """

    def __init__(self, settings: TrainingSettings, *, seed: int = 0) -> None:
        self.settings = settings
        self.seed = seed
        self.prior: tuple[float, float] | None = None

    def set_prior(self, slope: float, spread: float) -> SelectedRegressor:
        """Add the physics-prior line (``PriorLinearRegressor(slope, spread)``) to the candidates;
        with a single training fastener (no inner CV possible) it is the one used."""
        self.prior = (float(slope), float(spread))
        return self

    def fit(self, X: npt.ArrayLike, y: npt.ArrayLike, *, groups: npt.ArrayLike | None = None) -> SelectedRegressor:
        """Select and fit. Returns self.

        The inner CV holds out whole training fasteners (``inner_folds``; leave-one-out with
        fewer fasteners than folds). With one training fastener there is nothing to hold out:
        the physics prior line is used when there is one, else a linear fit.
        """
        Xa, ya = _xy(X, y)
        assert ya is not None
        cands = list(self.settings.scalar_candidates) + (["prior"] if self.prior is not None else [])
        g = np.asarray(groups) if groups is not None else np.arange(len(Xa)) % max(2, self.settings.inner_folds)
        n_groups = len(np.unique(g))
        self.cv_rmse_deg_: dict[str, float] = {}
        self.cv_abs_errors_deg_: np.ndarray | None = None
        self.cv_groups_: np.ndarray | None = None
        if len(cands) > 1 and n_groups >= 2:
            folds = grouped_kfold(g, min(self.settings.inner_folds, n_groups), seed=self.seed)
            oof: dict[str, np.ndarray] = {}
            for name in cands:
                pred = np.empty(len(ya))
                for tr, te in folds:
                    m = _candidate(name, self.settings, self.seed, self.prior)
                    m.fit(Xa[tr], ya[tr], groups=g[tr])
                    pred[te] = m.predict(Xa[te])
                oof[name] = pred
                self.cv_rmse_deg_[name] = float(np.sqrt(np.mean((pred - ya) ** 2)))
            self.chosen_ = min(cands, key=lambda n: (self.cv_rmse_deg_[n], cands.index(n)))
            self.cv_abs_errors_deg_ = np.abs(oof[self.chosen_] - ya)
            self.cv_groups_ = g
        elif n_groups < 2:
            self.chosen_ = "prior" if self.prior is not None else "linear"
        else:
            self.chosen_ = cands[0]
        self.model_ = _candidate(self.chosen_, self.settings, self.seed, self.prior).fit(Xa, ya, groups=g)
        return self

    @property
    def uncertainty_deg_(self) -> float | None:
        """The chosen candidate's inner-CV RMSE (degrees): how far a fastener the model has not
        seen is typically off; None without an inner CV."""
        return self.cv_rmse_deg_.get(self.chosen_)

    def predict(self, X: npt.ArrayLike) -> np.ndarray:
        """(N,) degrees."""
        Xa, _ = _xy(X)
        return np.asarray(self.model_.predict(Xa), dtype=np.float64)

    def info(self) -> dict[str, Any]:
        """What was chosen and why (for the JSON)."""
        return {"chosen": self.chosen_, "inner_cv_rmse_deg": dict(self.cv_rmse_deg_)}


class RidgeCV:
    """Standardised ridge regression, penalty chosen by grouped inner CV; NaN imputed by column
    means of the training set. scikit-learn style (``fit`` returns self, attributes end in _)."""

    def __init__(
        self, alphas: tuple[float, ...] = (1e-4, 1e-3, 1e-2, 1e-1, 1.0), inner_folds: int = 4, seed: int = 0
    ) -> None:
        self.alphas = alphas
        self.inner_folds = inner_folds
        self.seed = seed

    @staticmethod
    def _solve(A: np.ndarray, y: np.ndarray, alpha: float) -> np.ndarray:
        n, d = A.shape
        if d <= n:
            return np.linalg.solve(A.T @ A + alpha * n * np.eye(d), A.T @ y)
        return A.T @ np.linalg.solve(A @ A.T + alpha * n * np.eye(n), y)

    def _prep(self, X: np.ndarray, fit: bool) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        if fit:
            mean = np.nanmean(np.where(np.isfinite(X), X, np.nan), axis=0)
            self.fill_ = np.where(np.isfinite(mean), mean, 0.0)
        Xf = np.where(np.isfinite(X), X, self.fill_)
        if fit:
            self.mean_ = Xf.mean(axis=0)
            sd = Xf.std(axis=0)
            self.scale_ = np.where(sd > 1e-12, sd, 1.0)
        return (Xf - self.mean_) / self.scale_

    def fit(self, X: npt.ArrayLike, y: npt.ArrayLike, *, groups: npt.ArrayLike | None = None) -> RidgeCV:
        """Pick the penalty by grouped inner CV (2+ groups; one group: the strongest penalty),
        refit on everything. Returns self."""
        y = np.asarray(y, dtype=np.float64)
        X = np.asarray(X, dtype=np.float64)
        if len(X) != len(y):
            raise ValueError(f"X has {len(X)} rows and y {len(y)}")
        g = np.asarray(groups) if groups is not None else np.arange(len(y))
        # With one training fastener nothing can be held out: the strongest penalty (the
        # smallest departure from the mean) is the safe choice, not the weakest.
        best = (np.inf, self.alphas[-1])
        self.cv_abs_errors_deg_: np.ndarray | None = None
        """The chosen penalty's out-of-fold absolute errors (degrees) on the training scans."""
        self.cv_groups_: np.ndarray | None = g
        if len(np.unique(g)) >= 2 and len(self.alphas) > 1:
            folds = grouped_kfold(g, self.inner_folds, seed=self.seed)
            for a in self.alphas:
                err = []
                oof = np.empty(len(y))
                for tr, te in folds:
                    sub = RidgeCV((a,), seed=self.seed)
                    sub._fit_alpha(X[tr], y[tr], a)
                    oof[te] = sub.predict(X[te])
                    err.append(np.mean((oof[te] - y[te]) ** 2))
                e = float(np.mean(err))
                if e < best[0]:
                    best = (e, a)
                    self.cv_abs_errors_deg_ = np.abs(oof - y)
        self.alpha_ = best[1]
        self.uncertainty_deg_ = float(np.sqrt(best[0])) if np.isfinite(best[0]) else None
        """The chosen penalty's inner-CV RMSE (degrees): a fastener not seen is typically this far
        off; None without an inner CV."""
        self._fit_alpha(X, y, self.alpha_)
        return self

    def _fit_alpha(self, X: np.ndarray, y: np.ndarray, alpha: float) -> None:
        A = self._prep(X, fit=True)
        self.y_mean_ = float(y.mean())
        self.coef_ = self._solve(A, y - self.y_mean_, alpha)

    def predict(self, X: npt.ArrayLike) -> np.ndarray:
        """(N,) degrees."""
        return self._prep(np.asarray(X, dtype=np.float64), fit=False) @ self.coef_ + self.y_mean_


# -- the factories methods name (``Method.regressor``) ---------------------------------------------


def net_regressor(settings: TrainingSettings, seed: int) -> Any:
    """The paper's net (``AngleRegressor``: n sigmoid units, linear output), or an ensemble."""
    return build_net(settings, seed=seed)


def scalar_regressor(settings: TrainingSettings, seed: int) -> SelectedRegressor:
    """For one or two scalar features: the net, a linear fit or a monotone (isotonic) fit,
    whichever does best on an inner grouped CV of the training fasteners."""
    return SelectedRegressor(settings, seed=seed)


def ridge_regressor(settings: TrainingSettings, seed: int) -> RidgeCV:
    """Standardised ridge, penalty by an inner grouped CV (``inner_folds + 1`` folds)."""
    return RidgeCV(inner_folds=max(2, settings.inner_folds + 1), seed=seed)


__all__ = [
    "IsotonicRegressor",
    "LinearRegressor",
    "PriorLinearRegressor",
    "RidgeCV",
    "SelectedRegressor",
    "net_regressor",
    "pava",
    "ridge_regressor",
    "scalar_regressor",
]
