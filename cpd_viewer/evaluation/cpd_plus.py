"""Our methods beyond the paper, registered with the evaluation (``cpd_viewer.featuresets``).

``gap-plus``: the midpoint gap measured with the scan's own bar radius (circle fits to
cross-sections) and the centerline re-extracted with it; the same scalar regression protocol
as the paper's ``gap`` baseline, so only the measurement differs. ``cpd-plus``: CPD quantiles +
the clip's height profile + gap + bolt top + radius, standardised ridge regression with the
penalty picked by an inner fastener-grouped cross-validation (``RidgeCV``). ``profile``: the
clip's centerline height profile alone (CPD's heights, kept in place along the clip), the same
ridge.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.evaluation.methods import FeatureError, Method, RegressionSettings, register_method, scalar_regressor
from cpd_viewer.evaluation.splits import grouped_kfold
from cpd_viewer.featuresets import FeatureSetError, feature_vector


def _feature(name: str):
    """The evaluation's ``feature(result, reference, template)`` for a named feature set."""

    def fn(result, reference, template) -> npt.NDArray[np.float64]:
        try:
            return feature_vector(name, result, template)
        except FeatureSetError as err:
            raise FeatureError(str(err)) from err

    fn.__name__ = fn.__qualname__ = f"{name.replace('-', '_')}_feature"
    return fn


cpd_plus_features = _feature("cpd-plus")
profile_features = _feature("profile")
gap_plus_feature = _feature("gap-plus")


class RidgeCV:
    """Standardised ridge regression, penalty chosen by grouped inner CV; NaN imputed by column
    means of the training set. scikit-learn style (``fit`` returns self, attributes end in _)."""

    def __init__(self, alphas: tuple[float, ...] = (1e-4, 1e-3, 1e-2, 1e-1, 1.0), inner_folds: int = 4,
                 seed: int = 0) -> None:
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
        y = np.asarray(y, dtype=np.float64)
        X = np.asarray(X, dtype=np.float64)
        if len(X) != len(y):
            raise ValueError(f"X has {len(X)} rows and y {len(y)}")
        g = np.asarray(groups) if groups is not None else np.arange(len(y))
        best = (np.inf, self.alphas[0])
        if len(np.unique(g)) >= 3 and len(self.alphas) > 1:
            folds = grouped_kfold(g, self.inner_folds, seed=self.seed)
            for a in self.alphas:
                err = []
                for tr, te in folds:
                    sub = RidgeCV((a,), seed=self.seed)
                    sub._fit_alpha(X[tr], y[tr], a)
                    err.append(np.mean((sub.predict(X[te]) - y[te]) ** 2))
                e = float(np.mean(err))
                if e < best[0]:
                    best = (e, a)
        self.alpha_ = best[1]
        self._fit_alpha(X, y, self.alpha_)
        return self

    def _fit_alpha(self, X: np.ndarray, y: np.ndarray, alpha: float) -> None:
        A = self._prep(X, fit=True)
        self.y_mean_ = float(y.mean())
        self.coef_ = self._solve(A, y - self.y_mean_, alpha)

    def predict(self, X: npt.ArrayLike) -> np.ndarray:
        return self._prep(np.asarray(X, dtype=np.float64), fit=False) @ self.coef_ + self.y_mean_


def ridge_regressor(settings: RegressionSettings, seed: int) -> Any:
    return RidgeCV(inner_folds=max(2, settings.inner_folds + 1), seed=seed)


register_method(Method(
    name="cpd-plus", feature=cpd_plus_features, regressor=ridge_regressor, needs="features", version="3",
    description="CPD quantiles + clip height profile + arch gap (measured bar radius) + bolt top; grouped-CV ridge",
))


register_method(Method(
    name="gap-plus", feature=gap_plus_feature, regressor=scalar_regressor, needs="features", version="1",
    description="midpoint gap with the bar radius measured from the scan (circle fits) and the centerline "
                "re-extracted with it; the smallest binned underside over the block; same scalar regression as gap",
))


register_method(Method(
    name="profile", feature=profile_features, regressor=ridge_regressor, needs="features", version="1",
    description="the clip's centerline height profile (64 bins along its nominal centerline, measured radius); "
                "grouped-CV ridge",
))
