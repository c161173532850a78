"""The workspace's models: which registered model may serve, reading and registering model files,
predictions and suggestions.

A model is bound to the feature set and pipeline config it was trained on: it serves only while
the workspace uses both (:func:`incompatibility`). Files live in ``models/`` (``*.pt`` weights +
``*.json`` sidecar, ``cpd_viewer.model.persist``). :func:`save_and_register` writes both files
(each atomically, weights first) *before* the registry row exists, so a crash (even ``kill -9``)
leaves at most unregistered files, never a row without its complete files.

Functions take the pieces they need (store, cache, the feature set and config hash, the
workspace root), not a ``Workspace``. Torch is imported only when a model is read or written.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cpd_viewer.config import PipelineConfig, config_to_dict
from cpd_viewer.errors import ModelError

from .settings import LEGACY_FEATURES

if TYPE_CHECKING:
    from cpd_viewer.model import EnsembleRegressor
    from cpd_viewer.store import FeatureCache, LabelStore, ModelRecord


@dataclass(frozen=True)
class Suggestion:
    """The active model's estimate for one scan."""

    angle_deg: float
    std_deg: float | None
    """Ensemble spread (degrees)."""
    model_version: int
    relative_to: int | None = None
    """The reference scan a reference-relative estimate is relative to (None: absolute)."""
    note: str | None = None
    """Why there is no estimate (``angle_deg`` is NaN), e.g. the fastener has no reference."""
    flags: tuple[str, ...] = ()
    """What the model's training set says about this input (``workspace.neighbours``): an
    ambiguous feature value, a novel scan; empty when neither (or the model has no training set
    file)."""

    @property
    def relative(self) -> bool:
        """True for an estimate relative to the fastener's reference scan."""
        return self.relative_to is not None


def model_feature_set(rec: ModelRecord) -> str:
    """The feature set a registered model was trained on ('cpd' for models older than the setting)."""
    return str((rec.metrics or {}).get("feature_set") or LEGACY_FEATURES)


def incompatibility(
    rec: ModelRecord, *, feature_set: str, config_hash: str, fastener_types: tuple[str, ...] | None = None
) -> str | None:
    """Why a registered model cannot serve a workspace of this feature set and config (None: it
    can); with several ``fastener_types`` also of these types (its type indicator columns)."""
    fs = model_feature_set(rec)
    if fs != feature_set:
        return (
            f"model v{rec.version} was trained on feature set {fs!r}, the workspace uses "
            f"{feature_set!r}: retrain, or switch the feature set to {fs!r}"
        )
    if rec.config_hash != config_hash:
        return (
            f"model v{rec.version} was trained under pipeline config {rec.config_hash}, the workspace "
            f"config is {config_hash}: retrain, or switch back to that config"
        )
    if fastener_types is not None:
        trained = list((rec.metrics or {}).get("fastener_types") or [])
        if len(fastener_types) > 1 and trained != list(fastener_types):
            return (
                f"model v{rec.version} was trained for fastener types {trained or 'one type'}, the workspace has "
                f"{list(fastener_types)}: retrain"
            )
        if len(fastener_types) <= 1 and len(trained) > 1:
            return f"model v{rec.version} was trained for fastener types {trained}: retrain"
    return None


def compatible_models(
    store: LabelStore, *, feature_set: str, config_hash: str, fastener_types: tuple[str, ...] | None = None
) -> list[ModelRecord]:
    """Registered models of the feature set, config (and fastener types), oldest first."""
    return [
        r
        for r in store.list_models()
        if incompatibility(r, feature_set=feature_set, config_hash=config_hash, fastener_types=fastener_types) is None
    ]


def active_model(
    store: LabelStore, *, feature_set: str, config_hash: str, fastener_types: tuple[str, ...] | None = None
) -> ModelRecord | None:
    """The active model when it fits the feature set and config (and fastener types), else None."""
    rec = store.get_active_model()
    ok = (
        rec is not None
        and incompatibility(rec, feature_set=feature_set, config_hash=config_hash, fastener_types=fastener_types)
        is None
    )
    return rec if ok else None


def activate_compatible(
    store: LabelStore, *, feature_set: str, config_hash: str, fastener_types: tuple[str, ...] | None = None
) -> ModelRecord | None:
    """Keep the active model if it fits, else make the newest fitting one active (or none)."""
    cur = store.get_active_model()
    if (
        cur is not None
        and incompatibility(cur, feature_set=feature_set, config_hash=config_hash, fastener_types=fastener_types)
        is None
    ):
        return cur  # the user's choice among usable versions stays
    usable = compatible_models(store, feature_set=feature_set, config_hash=config_hash, fastener_types=fastener_types)
    rec = usable[-1] if usable else None
    if cur is not None or rec is not None:
        store.set_active_model(None if rec is None else rec.version)
    return rec


def model_path(root: Path, rec: ModelRecord) -> Path | None:
    """The weights file of a registered model (relative paths are relative to the workspace)."""
    if rec.path is None:
        return None
    p = Path(rec.path)
    return p if p.is_absolute() else root / p


def read_model(root: Path, rec: ModelRecord, *, feature_set: str, config_hash: str) -> EnsembleRegressor | None:
    """Read a registered model's files, checking they are what the registry and workspace say.

    Returns:
        The ensemble, or None when the record has no file.

    Raises:
        ModelError: Trained on another feature set or config (the message says what to do), or
            its files are missing, corrupt or do not match each other.
    """
    why = incompatibility(rec, feature_set=feature_set, config_hash=config_hash)
    if why is not None:
        raise ModelError(why)
    p = model_path(root, rec)
    if p is None:
        return None
    from cpd_viewer.model import load_model, read_metadata

    meta = read_metadata(p)
    extra = meta.get("metadata") or {}
    fs = extra.get("feature_set", LEGACY_FEATURES)
    if fs != feature_set:
        raise ModelError(f"{p}: trained on feature set {fs!r}, the workspace uses {feature_set!r}")
    # A 'cpd' model records its pipeline config natively; the others beside it (save_and_register).
    expected = config_hash if meta.get("config_hash") is not None else None
    if expected is None and extra.get("pipeline_config_hash") != config_hash:
        raise ModelError(
            f"{p}: trained under pipeline config {extra.get('pipeline_config_hash') or '(none recorded)'}, "
            f"the workspace config is {config_hash}; retrain"
        )
    return load_model(p, expected_config_hash=expected)  # type: ignore[return-value]


def save_and_register(
    store: LabelStore,
    root: Path,
    model: EnsembleRegressor,
    *,
    cfg: PipelineConfig,
    config_hash: str,
    feature_set: str,
    feature_key: str,
    trainer: str,
    metrics: dict[str, Any],
    training_set_id: str,
    workspace_name: str,
    activate: bool,
    fastener_types: list[str] | None = None,
    training_set: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[int, Path]:
    """Write the model's files into ``root/models/`` and register it (files first, then the row).

    ``training_set``: the model's inputs and labels, written beside the weights
    (``workspace.neighbours``) so its suggestions can say when they are ambiguous or novel.

    ``fastener_types``: with more than one, the model's inputs end with their one-hot indicator
    (``workspace.types``), recorded in the file's metadata.

    Returns:
        ``(version, weights path)``.
    """
    models = root / "models"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = models / f"model-{stamp}-{training_set_id[:8]}.pt"
    i = 1
    while path.exists() or path.with_suffix(".json").exists():
        path = models / f"model-{stamp}-{training_set_id[:8]}-{i}.pt"
        i += 1
    meta: dict[str, Any] = {
        "metrics": {"cv": metrics.get("cv")},
        "workspace": workspace_name,
        "feature_set": feature_set,
        "feature_key": feature_key,
    }
    pooled = fastener_types is not None and len(fastener_types) > 1
    if pooled:
        meta["fastener_types"] = list(fastener_types or [])
    if feature_set == "cpd" and not pooled:
        model.save(path, config=cfg, metadata=meta)
    else:  # the model file's config check wants features.p inputs: record the config beside it
        meta.update(pipeline_config=config_to_dict(cfg), pipeline_config_hash=config_hash)
        model.save(path, metadata=meta)
    if training_set is not None:
        from cpd_viewer.workspace.neighbours import save_training_set

        save_training_set(path, *training_set)
    version = store.register_model(
        config_hash=config_hash, trainer=trainer, n_labels=int(metrics.get("n_labels", 0)), metrics=metrics,
        path=str(path.relative_to(root)), training_set_id=training_set_id, activate=activate,
    )  # fmt: skip
    return version, path


def predict_all(
    store: LabelStore,
    cache: FeatureCache,
    model: EnsembleRegressor,
    version: int,
    key: str,
    extra_columns: Callable[[list[int]], np.ndarray] | None = None,
) -> int:
    """Store a model's predictions for every scan with cached features under ``key``; returns how
    many. ``extra_columns(scan_ids)`` gives columns appended to the features (the type indicator)."""
    scans = store.list_scans("all")
    m = cache.load_matrix([r.scan.sha256 for r in scans], key)
    by_sha = {r.scan.sha256: r.scan.id for r in scans}
    X = m.X.astype(np.float64)
    if extra_columns is not None and len(m.sha256):
        X = np.hstack([X, extra_columns([by_sha[s] for s in m.sha256])])
    if not len(m.sha256) or X.shape[1] != model.n_features_in_:
        return 0
    mean, std = model.predict_with_uncertainty(X)
    return store.put_predictions(
        version, [(by_sha[s], float(a), float(b)) for s, a, b in zip(m.sha256, mean, std, strict=True)]
    )


def check_model_files(root: Path, rec: ModelRecord) -> str | None:
    """Why a registered model's files are not whole (None when they are): missing weights or
    sidecar, or weights that do not match the sidecar's ``weights_sha256``. Reads no tensors."""
    import hashlib
    import json

    p = model_path(root, rec)
    if p is None:
        return None
    side = p.with_suffix(".json")
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
        blob = p.read_bytes()
    except FileNotFoundError as err:
        return f"model v{rec.version}: {err.filename} is missing"
    except (OSError, ValueError) as err:
        return f"model v{rec.version}: {side.name} unreadable ({err})"
    if not isinstance(meta, dict) or hashlib.sha256(blob).hexdigest() != meta.get("weights_sha256"):
        return f"model v{rec.version}: {p.name} does not match {side.name} (truncated or replaced)"
    return None


__all__ = [
    "Suggestion", "activate_compatible", "active_model", "check_model_files", "compatible_models",
    "incompatibility", "model_feature_set", "model_path", "predict_all", "read_model", "save_and_register",
]  # fmt: skip
