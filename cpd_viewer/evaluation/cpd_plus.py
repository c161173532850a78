"""``cpd-plus``: the paper's CPD profile plus descriptors that carry over between fasteners.

Features (``cpd_viewer.descriptors``): the sorted CPD profile at 64 quantiles, the clip's
centerline height along its length (64 arc-length bins, template frame: referenced to the base
plate), the middle arch's gap to the insulation block (with the bar radius measured from the
scan), the bolt-top height and the measured bar radius. Regressor: standardised ridge
regression whose penalty is picked by an inner fastener-grouped cross-validation of the
training set (linear models generalise across fasteners better than the net on these
features; see the README's accuracy section for the comparison), optionally bagged over
fasteners for an uncertainty.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.descriptors import compute_descriptors
from cpd_viewer.evaluation.methods import FeatureError, Method, RegressionSettings, register_method, scalar_regressor
from cpd_viewer.evaluation.splits import grouped_kfold

N_QUANTILES = 64
N_BINS = 64


def fill_along(profile: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Empty bins (NaN: under the washer, cropped) take the linear interpolation of their
    neighbours along the clip, so every scan yields a finite vector of the same meaning."""
    ok = np.isfinite(profile)
    if not ok.any():
        raise FeatureError("no centerline point matched the template's nominal clip centerline")
    idx = np.arange(len(profile))
    return np.interp(idx, idx[ok], profile[ok])


def cpd_plus_features(result, reference, template) -> npt.NDArray[np.float64]:
    """(N_QUANTILES + N_BINS + 3,) finite vector (see the module docstring)."""
    if not result.ok:
        raise FeatureError(f"{result.failed_stage} failed: {result.error}")
    d = compute_descriptors(result, template, n_bins=N_BINS)
    if not np.isfinite(d.gap.gap_mm):
        raise FeatureError(f"arch gap not measurable ({d.gap.n_arch_points} arch, {d.gap.n_block_points} block points)")
    radius = d.radius.radius_mm if np.isfinite(d.radius.radius_mm) else template.rod_radius_mm
    return np.r_[d.cpd_quantiles, fill_along(d.profile), d.gap.gap_mm, d.bolt_top_z_mm, radius]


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


def gap_plus_feature(result, reference, template) -> npt.NDArray[np.float64]:
    """(1,) the arch gap measured with the scan's own bar radius (``descriptors.measure_arch_gap``)."""
    if not result.ok:
        raise FeatureError(f"{result.failed_stage} failed: {result.error}")
    d = compute_descriptors(result, template, n_bins=N_BINS)
    if not np.isfinite(d.gap.gap_mm):
        raise FeatureError(f"arch gap not measurable ({d.gap.n_arch_points} arch, {d.gap.n_block_points} block points)")
    return np.array([d.gap.gap_mm])


register_method(Method(
    name="gap-plus", feature=gap_plus_feature, regressor=scalar_regressor, needs="features", version="1",
    description="midpoint gap with the bar radius measured from the scan (circle fits) and the centerline "
                "re-extracted with it; the smallest binned underside over the block; same scalar regression as gap",
))
