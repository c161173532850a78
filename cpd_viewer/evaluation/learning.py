"""Learning curves: held-out error against the number of labelled fasteners, and whether the
uncertainty a model states holds on fasteners it never saw.

An annotator starts with a few labelled fasteners, not 45. For each repetition the fasteners are
shuffled; the first ``n_test`` are held out, and the model is fitted on the first n of the rest
for every n in ``sizes`` (nested: the 5-fastener set contains the 3-fastener set), then scored on
the held-out fasteners. The curve is the mean (and spread) over repetitions.

Calibration: where the fitted regressor states an uncertainty (``uncertainty_deg_``: the inner
fastener-grouped CV RMSE of the scalar and ridge regressors), the fraction of held-out
predictions within 2 sigma of the label (a calibrated Gaussian statement covers ~95 %).

``fasteners_for(curve, target_states)``: the smallest n whose mean error is at most the target,
or an extrapolation of the curve's last points (``a + b / sqrt(n)``), or None.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cpd_viewer.config import PipelineConfig
from cpd_viewer.evaluation.extract import FeatureSpec, FeatureTable
from cpd_viewer.evaluation.methods import get_method
from cpd_viewer.model.settings import TrainingSettings

DEFAULT_SIZES = (1, 2, 3, 5, 10, 20, 45)
"""Labelled fasteners of the issue's learning curves."""


def learning_curve_arrays(
    X: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray,
    make_regressor: Callable[[int], Any],
    *,
    sizes: Sequence[int] = DEFAULT_SIZES,
    n_test: int = 5,
    repetitions: int = 5,
    seed: int = 0,
) -> dict[str, Any]:
    """The learning curve of (X, y) grouped by fastener (module docstring).

    Args:
        X: (N, d) inputs. y: (N,) angles (degrees). groups: (N,) fastener ids.
        make_regressor: ``fn(seed) -> unfitted regressor``.

    Returns:
        ``{"sizes": [n...], "n_test_fasteners", "repetitions", "points": {n: {"rmse_states_mean",
        "rmse_states_std", "rmse_states": [per repetition], "coverage_2sigma": mean or None,
        "sigma_deg": mean stated sigma or None, "n_test_scans"}}}``; sizes larger than the pool
        of training fasteners are left out.
    """
    fasteners = list(dict.fromkeys(np.asarray(groups).tolist()))
    groups = np.asarray(groups)
    pool_size = len(fasteners) - n_test
    sizes = [int(n) for n in sizes if 1 <= n <= pool_size]
    points: dict[int, dict[str, list[float]]] = {n: {"rmse": [], "cov": [], "sigma": [], "n": []} for n in sizes}
    for r in range(repetitions):
        order = list(np.random.default_rng(seed + 1000 * r).permutation(fasteners))
        test_f, pool = order[:n_test], order[n_test:]
        te = np.flatnonzero(np.isin(groups, test_f))
        if not len(te):
            continue
        for n in sizes:
            tr = np.flatnonzero(np.isin(groups, pool[:n]))
            if len(tr) < 2:
                continue
            model = make_regressor(seed + r)
            model.fit(X[tr], y[tr], groups=groups[tr])
            pred = np.asarray(model.predict(X[te]), np.float64).reshape(-1)
            err = pred - y[te]
            points[n]["rmse"].append(float(np.sqrt(np.mean(err**2))) / 45.0)
            points[n]["n"].append(len(te))
            sigma = getattr(model, "uncertainty_deg_", None)
            if sigma is not None and math.isfinite(sigma) and sigma > 0:
                points[n]["cov"].append(float(np.mean(np.abs(err) <= 2.0 * sigma)))
                points[n]["sigma"].append(float(sigma))
    out: dict[str, Any] = {}
    for n, p in points.items():
        if not p["rmse"]:
            continue
        a = np.asarray(p["rmse"])
        out[str(n)] = {
            "rmse_states_mean": float(a.mean()),
            "rmse_states_std": float(a.std(ddof=1)) if len(a) > 1 else 0.0,
            "rmse_states": [float(v) for v in a],
            "coverage_2sigma": float(np.mean(p["cov"])) if p["cov"] else None,
            "sigma_deg": float(np.mean(p["sigma"])) if p["sigma"] else None,
            "n_test_scans": int(np.mean(p["n"])),
        }
    return {"sizes": [int(n) for n in out], "n_test_fasteners": n_test, "repetitions": repetitions, "points": out}


def learning_curve(
    table: FeatureTable,
    spec: FeatureSpec,
    cfg: PipelineConfig,
    settings: TrainingSettings,
    *,
    sizes: Sequence[int] = DEFAULT_SIZES,
    n_test: int = 5,
    repetitions: int = 5,
    seed: int = 0,
) -> dict[str, Any]:
    """The learning curve of one method on one feature table (``learning_curve_arrays``)."""
    m = get_method(spec.method)
    X, idx = table.inputs(spec, cfg)
    items = table.items
    y = np.array([items[i].angle_deg for i in idx], np.float64)
    g = np.array([items[i].fastener for i in idx])
    pitch = table.dataset.pitch_mm
    return learning_curve_arrays(
        X,
        y,
        g,
        lambda sd: m.make_regressor(settings, sd, pitch),
        sizes=sizes,
        n_test=n_test,
        repetitions=repetitions,
        seed=seed,
    )


def fasteners_for(curve: dict[str, Any], target_states: float) -> dict[str, Any]:
    """How many labelled fasteners reach ``target_states`` by this curve.

    Returns:
        ``{"n": int or None, "how": "measured" | "extrapolated" | "not reached"}``: the smallest
        measured size at or below the target; else the ``a + b / sqrt(n)`` fit through the
        measured points (when it decreases and its floor ``a`` is below the target); else None.
    """
    pts = sorted((int(n), v["rmse_states_mean"]) for n, v in curve.get("points", {}).items())
    for n, e in pts:
        if e <= target_states:
            return {"n": n, "how": "measured"}
    if len(pts) >= 2:
        ns = np.array([n for n, _ in pts], np.float64)
        es = np.array([e for _, e in pts])
        A = np.c_[np.ones(len(ns)), 1.0 / np.sqrt(ns)]
        (a, b), *_ = np.linalg.lstsq(A, es, rcond=None)
        if b > 0 and a < target_states:
            n_need = int(math.ceil((b / (target_states - a)) ** 2))
            if n_need <= 10_000:
                return {"n": max(n_need, int(ns.max()) + 1), "how": "extrapolated", "floor_states": float(a)}
    return {"n": None, "how": "not reached"}


__all__ = ["DEFAULT_SIZES", "fasteners_for", "learning_curve", "learning_curve_arrays"]
