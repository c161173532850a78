"""The workspace's model at work: ``Workspace.suggestion`` (the estimate for one scan) and
``Workspace.retrain`` (features for the labelled scans, fastener-grouped CV, the final ensemble,
saved and registered, then predictions for every scan). The numerical part of a retrain on
arrays is ``training.fit_with_cv``; this module is the workspace's side of both.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from cpd_viewer.errors import ModelError
from cpd_viewer.evaluation.error_bound import BIG_ERROR_STATES, bound_message, worst_error_bound_deg
from cpd_viewer.featuresets import is_relative

from . import models as _models
from . import neighbours as _neighbours
from . import relative as _relative
from . import training as _training
from .learning import learning_report
from .models import Suggestion
from .settings import TrainingSettings, WorkspaceError
from .training import Progress, RetrainResult

if TYPE_CHECKING:
    from cpd_viewer.store import ModelRecord

    from .core import Workspace


def retrain(
    ws: Workspace,
    *,
    progress: Callable[[Progress], None] | None = None,
    cancel: threading.Event | None = None,
    settings: TrainingSettings | None = None,
) -> RetrainResult:
    """Train ``ws``'s ensemble on every current label (``Workspace.retrain``, which documents it)."""
    from cpd_viewer.model import TrainingCancelled

    st = settings or ws.settings.training
    t0 = time.perf_counter()

    def report(phase: str, frac: float, msg: str, info: Any = None) -> None:
        if progress is not None:
            progress(Progress(phase, float(min(max(frac, 0.0), 1.0)), msg, info))

    # 1. Features of the labelled scans (5 % of the bar).
    fs, cfg, h, fk = ws.model_features, ws.cfg, ws.config_hash, ws.feature_key
    labelled = [r.scan_id for r in ws.store.training_set(fk)]
    if is_relative(fs):  # the references need features too
        labelled = sorted({*labelled, *(ref.scan_id for ref in ws.store.references().values())})
    if len(labelled) < 2:
        raise WorkspaceError(f"need at least 2 labelled scans to train, have {len(labelled)}")
    report("features", 0.0, f"features for {len(labelled)} labelled scans")
    ws.compute_features(
        labelled, progress=lambda d, n: report("features", 0.05 * d / max(n, 1), f"features {d}/{n}"), cancel=cancel
    )
    if cancel is not None and cancel.is_set():
        raise TrainingCancelled("retrain cancelled")
    if fs != ws.model_features:
        raise WorkspaceError(f"the feature set changed to {ws.model_features!r} during the retrain; retrain again")
    ta = ws.training_arrays()
    X, y, groups = ta.X.astype(np.float64), ta.y, ta.groups
    n = len(y)
    if n < 2:
        why = ""
        if ta.excluded:
            first = next(iter(ta.excluded.values()))
            why = f"; {len(ta.excluded)} labelled scans have no {fs} features, e.g. {first}"
        raise WorkspaceError(f"need at least 2 labelled scans with {fs} features, have {n}{why}")
    states = sorted({int(a) for a in y})
    if len(states) < 2:
        raise WorkspaceError(f"all {n} labels are {states[0]} deg: label at least two different states first")

    # 2.-3. Grouped CV, then the final ensemble.
    fit = _training.fit_with_cv(
        X,
        y,
        groups,
        settings=st,
        feature_set=fs,
        pitch_mm=float(ws.template.thread_pitch_mm),
        report=report,
        cancel=cancel,
    )
    metrics = {
        "cv": fit.cv, "cv_folds": fit.folds, "cv_scans": int(np.isfinite(fit.y_cv).sum()), "train": fit.train,
        "n_labels": n, "n_fasteners": int(len(np.unique(groups))), "states": states,
        "excluded": len(ta.excluded), "trainer": st.trainer, "n_members": st.n_members,
        "n_hidden": fit.n_hidden, "feature_set": fs, "feature_key": fk, "p": int(X.shape[1]),
        "k": int(cfg.normals.k), "fastener_types": list(ws.fastener_types),
        "cv_predictions": {  # for the parity plot of this version
            "scan_id": [int(i) for i in ta.scan_ids],
            "group": [str(g) for g in groups],
            "y_true": [float(v) for v in y],
            "y_cv": [None if not np.isfinite(v) else round(float(v), 4) for v in fit.y_cv],
        },
    }  # fmt: skip
    cv_ok = np.isfinite(fit.y_cv)
    metrics["error_bound_deg"] = worst_error_bound_deg(np.abs(fit.y_cv - y)[cv_ok], groups[cv_ok])
    metrics["learning_curve"] = learning_report(X, y, groups, fs, float(ws.template.thread_pitch_mm), seed=st.seed)
    report("final", 0.96, "saving the model")
    version, path = _models.save_and_register(
        ws.store, ws.root, fit.model, cfg=cfg, config_hash=h, feature_set=fs, feature_key=fk,
        trainer=st.trainer, metrics=metrics, training_set_id=ta.training_set_id,
        workspace_name=ws.settings.name, activate=fs == ws.model_features,
        fastener_types=list(ws.fastener_types), training_set=(X, y),
    )  # fmt: skip
    with ws._lock:
        ws._models[version] = fit.model
    # 4. Predictions for every scan with features (the uncertainty queue).
    report("predict", 0.98, "predicting every scan")
    ws.predict_all(version)
    report("done", 1.0, f"model v{version} ready")
    return RetrainResult(
        version,
        metrics,
        y.copy(),
        fit.y_cv,
        groups.copy(),
        ta.scan_ids.copy(),
        n,
        path,
        dict(ta.excluded),
        time.perf_counter() - t0,
    )


def model_flags(rec: ModelRecord) -> tuple[str, ...]:
    """What a model's own cross-validation says about every one of its estimates: its bound of the
    worst error on an unseen fastener above two states (``evaluation.error_bound``)."""
    b = (rec.metrics or {}).get("error_bound_deg")
    if isinstance(b, (int, float)) and math.isfinite(b) and b > BIG_ERROR_STATES * 45.0:
        return (bound_message(float(b)) + "; labelling more fasteners narrows it",)
    return ()


def suggestion(ws: Workspace, scan_id: int, features: np.ndarray | None = None) -> Suggestion | None:
    """The active model's estimate for one scan (``Workspace.suggestion``, which documents it)."""
    rec = ws.active_model()
    if rec is None:
        return None
    weights = _models.model_path(ws.root, rec)
    relative = is_relative(ws.model_features)
    pred = ws.store.get_prediction(scan_id, rec.version)
    if features is None:
        features = ws.features_of(scan_id)
    if pred is not None and features is None:
        ref = ws.reference_of(scan_id) if relative else None
        return Suggestion(pred.angle_deg, pred.std_deg, rec.version, relative_to=None if ref is None else ref.scan_id)
    if features is None:
        return None
    if not relative:
        features = np.r_[np.asarray(features, np.float64), ws.type_columns([scan_id])[0]]
    x = np.asarray(features, np.float64)
    ref_id: int | None = None
    ref_angle = 0.0
    if relative:
        s = ws.store.get_scan(scan_id)
        rel = _relative.relative_input(ws.store, ws.cache, ws.feature_key, s.fastener_id if s else None, x)
        if isinstance(rel, str):
            return Suggestion(float("nan"), None, rec.version, note=rel)
        x, ref = rel
        ref_id, ref_angle = ref.scan_id, float(ref.angle_deg)
    flags = _neighbours.flags_for(weights, x) + model_flags(rec)
    if pred is not None:  # stored by predict_all or an earlier call: only the flags are new
        return Suggestion(pred.angle_deg, pred.std_deg, rec.version, relative_to=ref_id, flags=flags)
    try:
        model = ws.load_model(rec.version)
    except ModelError as err:
        import logging

        logging.getLogger(__name__).warning("%s", err)
        return None
    if model is None or model.n_features_in_ != len(x):
        return None
    mean, std = model.predict_with_uncertainty(x)
    angle = float(mean) + ref_angle
    ws.store.put_predictions(rec.version, [(scan_id, angle, float(std))])
    return Suggestion(angle, float(std), rec.version, relative_to=ref_id, flags=flags)
