"""``Workspace``: one directory's store, feature cache, scans, models and settings, for the CLI
and the app. Its methods are thin: the work is in the package's modules (``importing``,
``extraction``, ``models``, ``training``, ``queue``, ``export``, ``backup``), which take the
pieces they need rather than the whole workspace.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cpd_viewer.config import PipelineConfig, config_hash
from cpd_viewer.errors import ModelError
from cpd_viewer.featuresets import is_relative
from cpd_viewer.store import FeatureCache, LabelStore, TrainingArrays

from . import export as _export
from . import extraction as _extraction
from . import importing as _importing
from . import modelling as _modelling
from . import models as _models
from . import queue as _queue
from . import relative as _relative
from .extraction import FeatureOutcome, FeaturesReport
from .importing import ImportResult
from .models import Suggestion
from .settings import (
    DEFAULT_FEATURES,
    SETTINGS_FILE,
    SUBDIRS,
    SYNTHETIC_ANNOTATOR,
    Settings,
    TrainingSettings,
    WorkspaceError,
    check_feature_set,
    feature_key,
    read_settings,
    template_fingerprint,
    write_settings,
)
from .training import Progress, RetrainResult
from .types import FastenerTypesMixin

if TYPE_CHECKING:
    from cpd_viewer.model import EnsembleRegressor
    from cpd_viewer.pipeline import PipelineResult
    from cpd_viewer.scan import Scan
    from cpd_viewer.store import ModelRecord

SCAN_CACHE_SIZE = 4
"""Scans ``load_scan`` keeps in memory (the app's previous / next)."""


class Workspace(FastenerTypesMixin):
    """A workspace directory: store, feature cache, scans, models and settings.

    ::

        WORKSPACE/
          workspace.json        format, template path, pipeline config, model feature set, training settings
          cpd_viewer.sqlite     LabelStore: scans, append-only labels and flags, models, predictions
          scans/                imported scan files (copied in; the database stores relative paths)
          models/               trained ensembles (``*.pt`` + ``*.json`` sidecars)
          features/             FeatureCache: the CPD vector keyed by (scan sha256, pipeline config
                                hash), the model's feature set by (scan sha256, ``feature_key``)

    Thread-safe for the app's use: the store and cache lock themselves; the model cache and
    settings are guarded here. Create with :meth:`init`, open with :meth:`open`.
    """

    def __init__(self, root: str | os.PathLike[str], settings: Settings) -> None:
        self.root = Path(root).resolve()
        self.settings = settings
        self.store = LabelStore.in_workspace(self.root)
        self.cache = FeatureCache(self.features_dir)
        self._lock = threading.RLock()
        self._models: dict[int, EnsembleRegressor] = {}
        self._scan_cache: dict[int, Scan] = {}
        self._scan_order: list[int] = []
        self.store.put_config(self.cfg)

    # -- creation --------------------------------------------------------------------------
    @classmethod
    def init(
        cls,
        root: str | os.PathLike[str],
        *,
        template: str | os.PathLike[str] | None = None,
        cfg: PipelineConfig | None = None,
        training: TrainingSettings | None = None,
        features: str = DEFAULT_FEATURES,
        templates: dict[str, str] | None = None,
    ) -> Workspace:
        """Create a workspace (or open the existing one at ``root``, unchanged).

        Args:
            root: The directory (created with its parents).
            template: Template directory (None: the shipped WJ-8); stored absolute. Its name is
                the default fastener type.
            templates: Other fastener types -> their template directories (``workspace.types``).
            cfg: Pipeline config (default ``PipelineConfig()``).
            training: How Retrain trains (default ``TrainingSettings()``).
            features: The model's feature set (``FEATURE_SET_INFO``).

        Raises:
            WorkspaceError: Unknown feature set, or ``root`` is a file.
        """
        rootp = Path(root)
        if (rootp / SETTINGS_FILE).exists():
            return cls.open(rootp)
        check_feature_set(features)
        if rootp.exists() and not rootp.is_dir():
            raise WorkspaceError(f"{rootp}: exists and is not a directory")
        rootp.mkdir(parents=True, exist_ok=True)
        for sub in SUBDIRS:
            (rootp / sub).mkdir(exist_ok=True)
        tpl = None if template is None else str(Path(template).resolve())
        extra: dict[str, str | None] = {str(k): str(Path(v).resolve()) for k, v in (templates or {}).items()}
        settings = Settings(template=tpl, pipeline=cfg or PipelineConfig(), training=training or TrainingSettings(),
                            name=rootp.resolve().name, template_fingerprint=template_fingerprint(tpl),
                            model_features=features, templates=extra,
                            template_fingerprints={k: template_fingerprint(v) for k, v in extra.items()})  # fmt: skip
        write_settings(rootp, settings)
        return cls(rootp, settings)

    @classmethod
    def open(cls, root: str | os.PathLike[str]) -> Workspace:
        """Open an existing workspace (missing ``scans/``, ``models/``, ``features/`` are made).

        Raises:
            WorkspaceError: Not a workspace, or a bad ``workspace.json`` (one line naming it).
            StoreError: The labels database is not one, or is newer than this cpd_viewer.
        """
        settings = read_settings(root)
        rootp = Path(root)
        for sub in SUBDIRS:
            (rootp / sub).mkdir(exist_ok=True)
        return cls(rootp, settings)

    @staticmethod
    def exists(root: str | os.PathLike[str]) -> bool:
        """True when ``root`` holds a ``workspace.json``."""
        return (Path(root) / SETTINGS_FILE).is_file()

    def close(self) -> None:
        """Close the database and the cache."""
        self.store.close()
        self.cache.close()

    # -- paths and settings ----------------------------------------------------------------
    @property
    def scans_dir(self) -> Path:
        """``root/scans``: imported scan files."""
        return self.root / "scans"

    @property
    def models_dir(self) -> Path:
        """``root/models``: model files."""
        return self.root / "models"

    @property
    def features_dir(self) -> Path:
        """``root/features``: the feature cache."""
        return self.root / "features"

    @property
    def cfg(self) -> PipelineConfig:
        """The workspace's pipeline config: features, training and suggestions use it."""
        return self.settings.pipeline

    @property
    def config_hash(self) -> str:
        """``config_hash(self.cfg)``."""
        return config_hash(self.cfg)

    def _save_settings(self, settings: Settings) -> None:
        with self._lock:
            self.settings = settings
            write_settings(self.root, settings)

    def set_config(self, cfg: PipelineConfig) -> None:
        """Make ``cfg`` the workspace config (features are recomputed under it on demand); the
        newest model of that config becomes active (or none)."""
        with self._lock:
            self._save_settings(replace(self.settings, pipeline=cfg))
            self._models.clear()
        self.store.put_config(cfg)
        self._activate_compatible()

    def _activate_compatible(self) -> ModelRecord | None:
        return _models.activate_compatible(
            self.store,
            feature_set=self.model_features,
            config_hash=self.config_hash,
            fastener_types=self.fastener_types,
        )

    @property
    def model_features(self) -> str:
        """The feature set the model is trained on and predicts from."""
        return self.settings.model_features

    @property
    def feature_key(self) -> str:
        """Cache and stage-status key of the model's feature set under the workspace config."""
        return feature_key(self.config_hash, self.model_features)

    def set_model_features(self, name: str) -> ModelRecord | None:
        """Make ``name`` the model's feature set (written to workspace.json).

        Its vectors are computed on demand (``compute_features``; ``retrain`` does it for the
        labelled scans). The newest registered model of that feature set and config becomes the
        active one (None when there is none yet: no suggestions until a retrain).

        Returns:
            The model now active, or None.

        Raises:
            WorkspaceError: Unknown feature set.
        """
        check_feature_set(name)
        self._save_settings(replace(self.settings, model_features=name))
        return self._activate_compatible()

    # -- model compatibility -----------------------------------------------------------------
    @staticmethod
    def model_feature_set(rec: ModelRecord) -> str:
        """The feature set a registered model was trained on ('cpd' for models older than the setting)."""
        return _models.model_feature_set(rec)

    def incompatibility(self, rec: ModelRecord) -> str | None:
        """Why a registered model cannot serve this workspace now (None when it can)."""
        return _models.incompatibility(
            rec, feature_set=self.model_features, config_hash=self.config_hash, fastener_types=self.fastener_types
        )

    def compatible_models(self) -> list[ModelRecord]:
        """Registered models of the workspace's feature set and config, oldest first."""
        return _models.compatible_models(
            self.store,
            feature_set=self.model_features,
            config_hash=self.config_hash,
            fastener_types=self.fastener_types,
        )

    def active_model(self) -> ModelRecord | None:
        """The active model when it fits the workspace's feature set and config, else None."""
        return _models.active_model(
            self.store,
            feature_set=self.model_features,
            config_hash=self.config_hash,
            fastener_types=self.fastener_types,
        )

    def check_models(self) -> dict[int, str]:
        """Registered models whose files are not whole: version -> why (empty when all are)."""
        out = {}
        for rec in self.store.list_models():
            why = _models.check_model_files(self.root, rec)
            if why is not None:
                out[rec.version] = why
        return out

    # -- scans -----------------------------------------------------------------------------
    def scan_path(self, scan_id: int) -> Path:
        """The file of a scan (absolute).

        Raises:
            WorkspaceError: No such scan.
        """
        s = self.store.get_scan(scan_id)
        if s is None:
            raise WorkspaceError(f"{self.root}: no scan with id {scan_id}")
        return self.store.resolve(s.path)

    def load_scan(self, scan_id: int) -> Scan:
        """Read a scan's file (a few recent ones are kept in memory).

        Raises:
            WorkspaceError: No such scan. ScanLoadError: The file cannot be read.
        """
        from cpd_viewer.io import load_scan

        with self._lock:
            if scan_id in self._scan_cache:
                return self._scan_cache[scan_id]
        rec = self.store.get_scan(scan_id)
        if rec is None:
            raise WorkspaceError(f"{self.root}: no scan with id {scan_id}")
        scan = load_scan(self.store.resolve(rec.path), units=rec.units or "auto")
        with self._lock:
            self._scan_cache[scan_id] = scan
            self._scan_order.append(scan_id)
            while len(self._scan_order) > SCAN_CACHE_SIZE:
                self._scan_cache.pop(self._scan_order.pop(0), None)
        return scan

    def import_paths(
        self,
        paths: Iterable[str | os.PathLike[str]],
        *,
        copy: bool = True,
        units: str = "auto",
        source: str | None = None,
    ) -> ImportResult:
        """Import scan files and folders (recursively, every file ``load_scan`` reads).

        A file that cannot be read is reported in ``errors`` and skipped; the rest go in.
        """
        return _importing.import_paths(
            self.store, paths, copy=copy, units=units, source=source, fastener_type=self._fastener_type
        )

    def import_upload(self, filename: str, content: bytes, *, max_bytes: int | None = None) -> ImportResult:
        """Import one file uploaded through the browser (its name made safe, then copied into scans/).

        Raises:
            WorkspaceError: A name that is not a scan file's, or more than ``max_bytes`` (one line).
        """
        return _importing.import_upload(
            self.store, filename, content, max_bytes=max_bytes, fastener_type=self._fastener_type
        )

    def import_manifest(
        self,
        manifest: str | os.PathLike[str],
        *,
        copy: bool = True,
        label: bool | Callable[[dict[str, str]], bool] = True,
        annotator: str = SYNTHETIC_ANNOTATOR,
    ) -> ImportResult:
        """Import the scans a manifest CSV lists, with their labels (``importing.import_manifest``)."""
        return _importing.import_manifest(
            self.store,
            manifest,
            copy=copy,
            label=label,
            annotator=annotator,
            fastener_type=self._fastener_type,
            known_types=self.fastener_types,
        )

    # -- features --------------------------------------------------------------------------
    def features_of(self, scan_id: int) -> np.ndarray | None:
        """The scan's cached vector of the model's feature set (None: not computed, or failed)."""
        return self._cached(scan_id, self.feature_key)

    def cpd_features_of(self, scan_id: int) -> np.ndarray | None:
        """The scan's cached CPD vector under the workspace config (the stage plots, the cold start)."""
        return self._cached(scan_id, self.config_hash)

    def _cached(self, scan_id: int, key: str) -> np.ndarray | None:
        s = self.store.get_scan(scan_id)
        if s is None:
            return None
        e = self.cache.get(s.sha256, key)
        return None if e is None or not e.ok else e.features

    def feature_failure(self, scan_id: int) -> tuple[str, str] | None:
        """(stage, message) when the model's feature set is recorded as failed for this scan."""
        s = self.store.get_scan(scan_id)
        e = None if s is None else self.cache.get(s.sha256, self.feature_key)
        return None if e is None or e.ok else (e.failed_stage or "unknown", e.message or "")

    def has_features(self, scan_id: int) -> bool:
        """True when both cache entries of the scan (CPD, feature set) exist, as vector or failure."""
        s = self.store.get_scan(scan_id)
        return s is not None and all((s.sha256, k) in self.cache for k in {self.config_hash, self.feature_key})

    def record_result(self, scan_id: int, result: PipelineResult, outcome: FeatureOutcome | None = None) -> None:
        """Store a pipeline result computed elsewhere (the app's live run) under the workspace config.

        Args:
            scan_id: The scan.
            result: Its pipeline result; ignored unless computed under the workspace config.
            outcome: The model feature set's vector of ``result`` when the caller has it
                (``feature_set_outcome``); computed here when None.
        """
        if result.config_hash != self.config_hash:
            return
        s = self.store.get_scan(scan_id)
        if s is None:
            return
        tt = self.type_templates
        _extraction.record_result(
            self.store,
            self.cache,
            tt.template(s.fastener_type),
            scan_id,
            result,
            feature_set=self.model_features,
            outcome=outcome,
            template_fingerprint=tt.fingerprint(s.fastener_type),
        )

    def compute_features(
        self,
        scan_ids: Sequence[int] | None = None,
        *,
        workers: int | None = None,
        progress: Callable[[int, int], None] | None = None,
        cancel: threading.Event | None = None,
    ) -> FeaturesReport:
        """Features (via the cache) for the given scans (default: all), missing ones computed.

        Each run of the pipeline caches the CPD vector under the config hash and the model's
        feature set under ``feature_key`` (``extraction``); a failure is cached as one and shows
        in the store's stage status ("a stage failed" filter; excluded from training).

        Args:
            scan_ids: Which scans (default: all).
            workers: processes (default: both cores, ``min(2, os.cpu_count())``); 1 runs in-process.
            progress: called with (done, total).
            cancel: When set, scans not started yet are left for later.
        """
        tt = self.type_templates
        return _extraction.compute_features(
            self.store, self.cache, cfg=self.cfg, feature_set=self.model_features, template_dir=self.template_dir,
            scan_ids=scan_ids, workers=workers, progress=progress, cancel=cancel,
            templates={t: tt.dirs[t] for t in tt.types}, default_type=tt.default,
        )  # fmt: skip

    # -- models ----------------------------------------------------------------------------
    def training_arrays(self) -> TrainingArrays:
        """``LabelStore.training_arrays`` of the model's feature set under the workspace config
        (for a reference-relative set: relative to each fastener's reference, ``relative``),
        with the fastener-type indicator columns when the workspace has several types (not for a
        relative set: each fastener's own reference already takes its type's offset out)."""
        ta = self.store.training_arrays(self.feature_key, self.cache)
        if is_relative(self.model_features):
            return _relative.relative_arrays(ta, self.store, self.cache, self.feature_key)
        return self._with_types(ta)

    # -- reference scans (the reference-relative feature sets) -----------------------------
    def set_reference(self, scan_id: int, angle_deg: float | None = None, *, annotator: str) -> Any:
        """Make a scan its fastener's reference (``store.Reference``) for the relative feature sets.

        Args:
            scan_id: The reference scan (its fastener must be known).
            angle_deg: Its bolt angle; None takes its current label (the state must be known).
            annotator: Who said so.

        Raises:
            WorkspaceError: The scan has no label and no angle was given, or no fastener id.
        """
        from cpd_viewer.errors import StoreError

        if angle_deg is None:
            lab = self.store.current_label(scan_id)
            if lab is None:
                raise WorkspaceError(f"scan {scan_id}: label its state first (or give the reference angle)")
            angle_deg = float(lab.angle_deg)
        try:
            return self.store.set_reference(scan_id, float(angle_deg), annotator=annotator)
        except StoreError as err:
            raise WorkspaceError(str(err)) from err

    def reference_of(self, scan_id: int) -> Any:
        """The reference (``store.Reference``) of the scan's fastener, or None."""
        s = self.store.get_scan(scan_id)
        return None if s is None or not s.fastener_id else self.store.get_reference(s.fastener_id)

    def labelled_feature_values(self, feature_set: str = "gap-plus") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Labels and cached one-number feature values of every labelled scan that has them.

        For the app's "gap vs label" plot: ``gap-plus`` is one number (the arch gap, mm).

        Returns:
            (angles_deg (n,), values (n,), scan_ids (n,)); empty when the set is not cached.
        """
        ta = self.store.training_arrays(feature_key(self.config_hash, feature_set), self.cache)
        if not len(ta.y) or ta.X.shape[1] != 1:
            return np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
        return ta.y.copy(), ta.X[:, 0].astype(np.float64), ta.scan_ids.copy()

    def load_model(self, version: int | None = None) -> EnsembleRegressor | None:
        """A registered model (the active one when None); None when there is none.

        Raises:
            ModelError: The model was trained on another feature set or pipeline config (the
                message says which and what to do), or its files are missing or corrupt.
        """
        rec = self.store.get_active_model() if version is None else self.store.get_model(version)
        if rec is None or rec.path is None:
            return None
        why = self.incompatibility(rec)
        if why is not None:
            raise ModelError(why)
        with self._lock:
            if rec.version in self._models:
                return self._models[rec.version]
        model = _models.read_model(self.root, rec, feature_set=self.model_features, config_hash=self.config_hash)
        if model is not None:
            with self._lock:
                self._models[rec.version] = model
        return model

    def suggestion(self, scan_id: int, features: np.ndarray | None = None) -> Suggestion | None:
        """The active model's estimate: stored prediction, else computed from ``features`` (the
        model feature set's vector; the cached one when None). None without a usable model."""
        return _modelling.suggestion(self, scan_id, features)

    def predict_all(self, version: int | None = None) -> int:
        """Store predictions of a model for every scan with cached features; returns how many."""
        rec = self.store.get_active_model() if version is None else self.store.get_model(version)
        if rec is None:
            return 0
        model = self.load_model(rec.version)
        if model is None:
            return 0
        if is_relative(self.model_feature_set(rec)):
            return _relative.predict_all_relative(self.store, self.cache, model, rec.version, self.feature_key)
        return _models.predict_all(
            self.store,
            self.cache,
            model,
            rec.version,
            self.feature_key,
            extra_columns=self.type_columns if len(self.fastener_types) > 1 else None,
        )

    def retrain(
        self,
        *,
        progress: Callable[[Progress], None] | None = None,
        cancel: threading.Event | None = None,
        settings: TrainingSettings | None = None,
    ) -> RetrainResult:
        """Train the ensemble on every current label, with fastener-grouped cross-validation.

        Steps: features for labelled scans (cache, both cores) -> grouped k-fold CV (out-of-fold
        predictions: RMSE in degrees, states and mm, the parity plot) -> the final ensemble on all
        labels -> saved to models/ (files first), registered as a new version, made active ->
        predictions for every scan with features (the uncertainty queue).

        Args:
            progress: Called with ``Progress`` events (fractions rise to 1.0).
            cancel: Set it to stop (between folds, after an epoch).
            settings: Instead of the workspace's ``TrainingSettings``.

        Raises:
            WorkspaceError: too few labels (a message a person can act on).
            TrainingCancelled: ``cancel`` was set.
        """
        return _modelling.retrain(self, progress=progress, cancel=cancel, settings=settings)

    # -- the "next most useful scan" queue -------------------------------------------------
    def next_useful(self, *, exclude: Iterable[int] = (), min_per_state: int = 2) -> int | None:
        """The unlabelled scan whose label would help the model most (``queue.next_useful``)."""
        tt = self.type_templates
        return _queue.next_useful(
            self.store,
            self.cache,
            config_hash=self.config_hash,
            model=self.active_model(),
            types=(tt.types, tt.default) if len(tt.types) > 1 else None,
            exclude=exclude,
            min_per_state=min_per_state,
        )

    # -- export and backup -----------------------------------------------------------------
    def export_labels_csv(self, path: str | os.PathLike[str], *, include_unlabelled: bool = False) -> int:
        """Current labels with the CPD vector (workspace config) as CSV; returns the rows written."""
        return _export.export_labels_csv(
            self.store, self.cache, self.config_hash, path, include_unlabelled=include_unlabelled
        )

    def export_labels_csv_bytes(self, *, include_unlabelled: bool = False) -> bytes:
        """``export_labels_csv`` as bytes (the app's download)."""
        return _export.export_labels_csv_bytes(
            self.store, self.cache, self.config_hash, include_unlabelled=include_unlabelled
        )


__all__ = ["Workspace"]
