"""Retraining the workspace's model: fastener-grouped cross-validation, then the final ensemble.

:func:`fit_with_cv` is the numerical part of ``Workspace.retrain`` on arrays (no store, no
files): out-of-fold predictions over fastener-grouped folds (the parity plot and the CV RMSE in
degrees, states and mm), then the ensemble on every label. Nets come from the one factory,
``cpd_viewer.model.build_net``, with the workspace's ``TrainingSettings``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cpd_viewer.model.settings import TrainingSettings, build_net

if TYPE_CHECKING:
    from cpd_viewer.model import EnsembleRegressor, TrainInfo


@dataclass(frozen=True)
class Progress:
    """A retrain progress event (the app's progress bar and loss curve)."""

    phase: str
    """'features' | 'cv' | 'final' | 'predict' | 'done'."""
    fraction: float
    """0..1 over the whole job."""
    message: str
    info: TrainInfo | None = None
    """The model's per-epoch callback payload, when training."""


@dataclass(frozen=True)
class RetrainResult:
    """What ``Workspace.retrain`` made."""

    version: int
    metrics: dict[str, Any]
    """``cv`` (fastener-grouped CV: rmse_deg, rmse_states, rmse_mm, ...), ``train``, counts, settings."""
    y_true: np.ndarray
    """(n,) labels of the CV predictions (degrees)."""
    y_cv: np.ndarray
    """(n,) out-of-fold predictions (degrees); NaN when CV was impossible (< 2 fasteners)."""
    groups: np.ndarray
    scan_ids: np.ndarray
    n_labels: int
    model_path: Path
    excluded: dict[int, str]
    seconds: float


@dataclass(frozen=True)
class FitResult:
    """What ``fit_with_cv`` returns."""

    model: EnsembleRegressor
    """The final ensemble, fitted on every sample."""
    y_cv: np.ndarray
    """(n,) out-of-fold predictions (degrees), NaN where no fold could predict."""
    cv: dict[str, Any] | None
    """``compute_metrics`` of the out-of-fold predictions, None without any."""
    train: dict[str, Any]
    """``compute_metrics`` of the final ensemble on its training samples."""
    folds: int
    n_hidden: int


def groups_or_none(groups: np.ndarray) -> np.ndarray | None:
    """Fastener groups for the model's validation split, or None when there is only one fastener."""
    return groups if len(np.unique(groups)) >= 2 else None


def fit_with_cv(
    X: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray,
    *,
    settings: TrainingSettings,
    feature_set: str,
    pitch_mm: float,
    report: Callable[[str, float, str, Any], None],
    cancel: threading.Event | None = None,
) -> FitResult:
    """Grouped k-fold CV (``settings.cv_folds``, ``cv_members`` nets per fold), then the final
    ensemble (``n_members`` nets) on every sample.

    Args:
        X: (n, p) features; y: (n,) labels (degrees); groups: (n,) fastener ids.
        settings: The workspace's training settings.
        feature_set: The inputs' feature set (its default hidden units when ``n_hidden`` is None).
        pitch_mm: Thread pitch for the metrics in mm.
        report: ``report(phase, fraction, message, info)``; fractions 0.05 .. 0.95 of the retrain.
        cancel: Checked between folds and after every epoch.

    Raises:
        TrainingCancelled: ``cancel`` was set.
    """
    from cpd_viewer.evaluation.metrics import compute_metrics
    from cpd_viewer.evaluation.splits import grouped_kfold
    from cpd_viewer.model import TrainingCancelled

    st = settings
    n_hidden = st.hidden_units(feature_set)

    def check_cancel() -> None:
        if cancel is not None and cancel.is_set():
            raise TrainingCancelled("retrain cancelled")

    n = len(y)
    n_groups = len(np.unique(groups))
    folds = grouped_kfold(groups, min(st.cv_folds, n_groups), seed=st.seed) if n_groups >= 2 else []
    total_work = len(folds) * st.cv_members + st.n_members
    done = 0.0

    def cb_for(phase: str, base_done: float, label: str) -> Callable[[TrainInfo], bool]:
        def cb(info: TrainInfo) -> bool:
            if cancel is not None and cancel.is_set():
                return False
            units = base_done + info.progress * info.n_members
            report(phase, 0.05 + 0.9 * units / max(total_work, 1), label, info)
            return True

        return cb

    # Fastener-grouped CV: out-of-fold predictions.
    y_cv = np.full(n, np.nan)
    for fi, (tr, te) in enumerate(folds):
        check_cancel()
        if len(np.unique(y[tr])) < 2 or len(tr) < 2:
            continue
        m = build_net(st, seed=st.seed + fi, n_hidden=n_hidden, n_members=st.cv_members, ensemble=True)
        m.fit(
            X[tr],
            y[tr],
            groups=groups_or_none(groups[tr]),
            callback=cb_for("cv", done, f"cross-validation fold {fi + 1}/{len(folds)}"),
        )
        y_cv[te] = m.predict(X[te])
        done += st.cv_members
    ok = np.isfinite(y_cv)
    cv = compute_metrics(y[ok], y_cv[ok], pitch_mm=pitch_mm).to_dict() if ok.any() else None

    # The final ensemble on every label.
    check_cancel()
    model = build_net(st, seed=st.seed, n_hidden=n_hidden, n_members=st.n_members, ensemble=True)
    model.fit(
        X, y, groups=groups_or_none(groups), callback=cb_for("final", done, f"final ensemble ({st.n_members} nets)")
    )
    check_cancel()
    train = compute_metrics(y, model.predict(X), pitch_mm=pitch_mm).to_dict()
    return FitResult(model, y_cv, cv, train, len(folds), n_hidden)  # type: ignore[arg-type]


__all__ = ["FitResult", "Progress", "RetrainResult", "fit_with_cv", "groups_or_none"]
