"""How the workspace model's error falls with labelled fasteners, and how many more to label.

After each retrain the labelled fasteners are re-split (one or a few held out per repetition) and
a fast regressor of the same kind as the evaluation's (a scalar fit with the thread pitch's
physics prior for one-number feature sets, a grouped-CV ridge for vectors) is fitted on 1, 2, 3,
... of the others: the held-out RMSE per number of labelled fasteners is the curve the Model tab
shows, and ``fasteners_for`` says how many fasteners a target error needs (measured, or an
``a + b / sqrt(n)`` extrapolation). It is an estimate of the trend, not of the net's own error
(the retrain's cross-validation reports that).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cpd_viewer.evaluation.learning import DEFAULT_SIZES, fasteners_for, learning_curve_arrays
from cpd_viewer.evaluation.methods import GAP_TRAVEL_PER_MM

PRIOR_TRAVEL_PER_UNIT: dict[str, tuple[float, float]] = {
    "gap-plus": (GAP_TRAVEL_PER_MM, 0.25),
    "rel-gap": (GAP_TRAVEL_PER_MM, 0.25),
    "rel-top": (-1.0, 0.05),
    "top": (-1.0, 0.05),
}
"""Feature set -> (mm of bolt travel per unit of the feature, prior spread): ``PriorLinearRegressor``."""

TARGETS_STATES = (0.2, 0.1)


def learning_report(
    X: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray,
    feature_set: str,
    pitch_mm: float,
    *,
    repetitions: int = 5,
    seed: int = 0,
) -> dict[str, Any] | None:
    """The curve (``evaluation.learning.learning_curve_arrays``) and the fasteners needed for
    ``TARGETS_STATES``; None with fewer than 2 labelled fasteners."""
    from cpd_viewer.evaluation.regressors import RidgeCV, SelectedRegressor
    from cpd_viewer.model.settings import TrainingSettings

    n_f = len(np.unique(groups))
    if n_f < 2:
        return None
    n_test = max(1, n_f // 5)
    sizes = sorted({*(n for n in DEFAULT_SIZES if n <= n_f - n_test), n_f - n_test})
    prior = PRIOR_TRAVEL_PER_UNIT.get(feature_set)
    settings = TrainingSettings.evaluation(scalar_candidates=("linear", "isotonic"))

    def make(sd: int) -> Any:
        if X.shape[1] == 1:
            reg = SelectedRegressor(settings, seed=sd)
            if prior is not None:
                reg.set_prior(360.0 / pitch_mm * prior[0], prior[1])
            return reg
        return RidgeCV(seed=sd)

    curve = learning_curve_arrays(
        np.asarray(X, np.float64),
        np.asarray(y, np.float64),
        np.asarray(groups),
        make,
        sizes=sizes,
        n_test=n_test,
        repetitions=repetitions,
        seed=seed,
    )
    curve["fasteners_for"] = {str(t): fasteners_for(curve, t) for t in TARGETS_STATES}
    curve["labelled_fasteners"] = int(n_f)
    return curve


def more_fasteners_text(curve: dict[str, Any] | None, target: float = 0.2) -> str:
    """One line for people: how many more fasteners to label for ``target`` states."""
    if not curve:
        return "Label at least two fasteners to see how the error falls with more."
    need = curve.get("fasteners_for", {}).get(str(target)) or {}
    have = int(curve.get("labelled_fasteners", 0))
    if need.get("n") is None:
        return f"With these features the curve does not reach {target} states; more fasteners will not get there."
    more = max(0, int(need["n"]) - (have - int(curve.get("n_test_fasteners", 1))))
    if more == 0:
        return f"{target} states reached with the fasteners labelled ({have})."
    how = "about " if need.get("how") == "extrapolated" else ""
    return f"Label {how}{more} more fastener{'s' if more != 1 else ''} for {target} states (now {have})."


__all__ = ["PRIOR_TRAVEL_PER_UNIT", "learning_report", "more_fasteners_text"]
