"""The workspace on disk, GUI-free so the CLI and the web app share it.

::

    WORKSPACE/
      workspace.json        format, template path, pipeline config, model feature set, training settings
      cpd_viewer.sqlite     LabelStore: scans, append-only labels and flags, models, predictions
      scans/                imported scan files (copied in; the database stores relative paths)
      models/               trained ensembles (``*.pt`` + ``*.json`` sidecars)
      features/             FeatureCache: the CPD vector keyed by (scan sha256, pipeline config hash),
                            the model's feature set by (scan sha256, ``feature_key``)

``Workspace.init(root)`` creates one, ``Workspace.open(root)`` opens it. Everything that writes
goes through the store (one transaction per write) or an atomic file replace.

The model's inputs are a named feature set (``cpd_viewer.featuresets``; ``model_features`` in
workspace.json): ``gap-plus`` by default (the middle arch's gap to the insulation block with the
bar radius measured from the scan), ``cpd`` (the paper's vector, kept as the reference) or
``cpd-plus``. Its vectors are cached under ``feature_key(config_hash, name)``, which also holds a
fingerprint of the code that computes them; a scan whose feature set cannot be computed (the
pipeline failed, or e.g. the arch gap is not measurable) is a recorded failure under that key
(stage = the pipeline stage, or the feature set's name), never a zero vector.
"""

from __future__ import annotations

import csv
import functools
import json
import logging
import math
import os
import re
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cpd_viewer.atomic import atomic_path, write_json
from cpd_viewer.config import PipelineConfig, config_from_dict, config_hash, config_to_dict
from cpd_viewer.errors import CpdError, ModelError, ScanLoadError
from cpd_viewer.store import ANGLES_DEG, CacheEntry, FeatureCache, LabelStore, ScanFilter, sha256_file

if TYPE_CHECKING:
    from cpd_viewer.model import EnsembleRegressor, TrainInfo
    from cpd_viewer.store import ModelRecord
    from cpd_viewer.pipeline import PipelineResult
    from cpd_viewer.scan import Scan
    from cpd_viewer.template import Template

log = logging.getLogger(__name__)

FORMAT = "cpd_viewer.workspace/1"
SETTINGS_FILE = "workspace.json"
SCAN_SUFFIXES = (".ply", ".pcd", ".xyz", ".txt", ".csv", ".npy", ".npz", ".las", ".laz")
"""Files an import of a folder picks up (what ``cpd_viewer.io.load_scan`` reads)."""
SYNTHETIC_ANNOTATOR = "synthetic-truth"
"""Annotator of labels taken from a synthetic manifest's truth."""
IMPORTED_CONFIG = "imported"
"""Config hash recorded on labels that came from a file, not from someone looking at a pipeline."""

FEATURE_SET_INFO: dict[str, str] = {
    "gap-plus": "the middle arch's gap to the insulation block (mm), bar radius measured from the scan",
    "cpd": "the paper's sorted centerline-to-bolt-top distances (p values), the reference",
    "cpd-plus": "CPD quantiles + clip height profile + arch gap + bolt top + bar radius",
}
"""The feature sets a workspace model can use (the names of ``cpd_viewer.featuresets.FEATURE_SETS``), described."""
DEFAULT_FEATURES = "gap-plus"
"""Feature set of a new workspace."""
LEGACY_FEATURES = "cpd"
"""Feature set of a workspace.json written before the setting existed (its models are CPD models)."""
HIDDEN_UNITS: dict[str, int] = {"cpd": 10, "gap-plus": 3, "cpd-plus": 3}
"""Hidden units per feature set when ``TrainingSettings.n_hidden`` is None. 'cpd' keeps the
paper's n = 10. Measured by fastener-grouped CV on the demo workspace (5 fasteners x 14 states,
scale 0.5, 3 seeds; ``cpd-viewer demo``): gap-plus n = 1/2/3/5 gave 0.124/0.127/0.123/0.123
states over all 5 fasteners, 0.164/0.153/0.152/0.159 over the 3 labelled ones, so the 1-D input
gets a 3-unit net; cpd-plus (131 inputs, ~40 labels) n = 3/10 gave 1.29/1.25 states (worst seed
1.45/1.54): the smaller net, within the seed spread and a third of the weights."""


def feature_key(cfg_hash: str, feature_set: str) -> str:
    """The feature-cache key of a feature set's vectors under a pipeline config.

    'cpd' is the pipeline's own output, keyed by the config hash as it always was; the others
    add the set's name and ``features_fingerprint()``, so a change of the code that computes
    them (descriptors, feature sets, core stages) never serves a stale vector.
    """
    if feature_set not in FEATURE_SET_INFO:
        raise WorkspaceError(f"unknown feature set {feature_set!r}; known: {', '.join(FEATURE_SET_INFO)}")
    return cfg_hash if feature_set == "cpd" else f"{cfg_hash}/{feature_set}/{features_fingerprint()}"


@functools.lru_cache(maxsize=1)
def features_fingerprint() -> str:
    """16 hex digits over the sources a feature-set vector depends on (read once per process)."""
    from cpd_viewer.provenance import feature_code_fingerprint

    try:
        return feature_code_fingerprint()
    except ValueError as err:  # pragma: no cover - a broken install
        raise WorkspaceError(f"cannot fingerprint the feature code: {err}") from err


class WorkspaceError(CpdError):
    """A workspace directory is missing, malformed, or an operation on it cannot proceed."""


# -- settings ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainingSettings:
    """How 'Retrain' trains (stored in workspace.json)."""

    n_members: int = 5
    """Ensemble members of the registered model (their spread is the suggestion's uncertainty)."""
    cv_members: int = 1
    """Members per cross-validation fold (1 keeps CV cheap; the CV RMSE is of a single net)."""
    cv_folds: int = 5
    """Fastener-grouped folds (at most the number of fasteners)."""
    trainer: str = "lm"
    n_hidden: int | None = None
    """Hidden units; None: the feature set's default (``HIDDEN_UNITS``: the paper's 10 for 'cpd',
    3 for the one-number 'gap-plus')."""
    max_iter: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_members < 1 or self.cv_members < 1:
            raise ValueError("n_members and cv_members must be >= 1")
        if self.cv_folds < 2:
            raise ValueError(f"cv_folds must be >= 2, got {self.cv_folds}")
        if self.n_hidden is not None and self.n_hidden < 1:
            raise ValueError(f"n_hidden must be >= 1 (or None for the feature set's default), got {self.n_hidden}")

    def hidden_units(self, feature_set: str) -> int:
        """The net's hidden units for a feature set."""
        return self.n_hidden if self.n_hidden is not None else HIDDEN_UNITS.get(feature_set, 10)


@dataclass(frozen=True)
class Settings:
    template: str | None = None
    """Template directory (absolute, or relative to the workspace); None = the shipped WJ-8."""
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    training: TrainingSettings = field(default_factory=TrainingSettings)
    name: str = "workspace"
    template_fingerprint: str | None = None
    """sha256 (16 hex) of the template's files when the workspace was made: features and models
    are only valid for that template (the config hash does not cover it)."""
    model_features: str = DEFAULT_FEATURES
    """The feature set the model is trained on and predicts from (``FEATURE_SET_INFO``)."""

    def __post_init__(self) -> None:
        if self.model_features not in FEATURE_SET_INFO:
            raise ValueError(f"model_features must be one of {', '.join(FEATURE_SET_INFO)}, got {self.model_features!r}")

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "name": self.name,
            "template": self.template,
            "pipeline": config_to_dict(self.pipeline),
            "model_features": self.model_features,
            "training": asdict(self.training),
            "template_fingerprint": self.template_fingerprint,
        }

    @staticmethod
    def from_json(data: dict[str, Any], where: str) -> Settings:
        if data.get("format") != FORMAT:
            raise WorkspaceError(f"{where}: format is {data.get('format')!r}, expected {FORMAT!r}")
        try:
            return Settings(
                template=data.get("template"),
                pipeline=config_from_dict(data.get("pipeline") or {}),
                training=TrainingSettings(**(data.get("training") or {})),
                name=str(data.get("name") or "workspace"),
                template_fingerprint=data.get("template_fingerprint"),
                model_features=str(data.get("model_features", LEGACY_FEATURES)),
            )
        except (TypeError, ValueError) as err:
            raise WorkspaceError(f"{where}: {err}") from err


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    write_json(path, data, indent=2)


# -- reports ----------------------------------------------------------------------------------


@dataclass
class ImportResult:
    """What an import did."""

    added: list[int] = field(default_factory=list)
    """New scan ids."""
    existing: list[int] = field(default_factory=list)
    """Scans already in the workspace (same content)."""
    labelled: int = 0
    """Labels written (manifest imports)."""
    errors: list[str] = field(default_factory=list)
    """One line per file that could not be imported."""

    def summary(self) -> str:
        s = f"{len(self.added)} scans added, {len(self.existing)} already present"
        if self.labelled:
            s += f", {self.labelled} labels"
        if self.errors:
            s += f", {len(self.errors)} failed"
        return s


@dataclass
class FeaturesReport:
    """What ``compute_features`` did, counted for the model's feature set."""

    computed: int = 0
    """Scans whose vector was computed now."""
    failed: int = 0
    """Scans recorded as failures now (pipeline or feature set)."""
    cached: int = 0
    """Scans that had both entries already (vector or failure)."""
    errors: list[str] = field(default_factory=list)
    failed_stages: dict[str, int] = field(default_factory=dict)
    """Failures of this run per stage (a pipeline stage, or the feature set's name)."""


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
    version: int
    metrics: dict[str, Any]
    """``cv`` (fastener-grouped CV: rmse_deg, rmse_states, rmse_mm, ...), ``train_rmse_deg``..."""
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
class Suggestion:
    angle_deg: float
    std_deg: float | None
    model_version: int


@dataclass(frozen=True)
class FeatureOutcome:
    """One scan's vector of one feature set, or why there is none."""

    vector: np.ndarray | None
    stage: str | None = None
    """The pipeline stage that failed, or the feature set's name when only the set failed."""
    message: str | None = None

    @property
    def ok(self) -> bool:
        return self.vector is not None


def feature_set_outcome(result: PipelineResult, template: Template, feature_set: str) -> FeatureOutcome:
    """The feature set's vector of a pipeline result (``cpd_viewer.featuresets``), failures named."""
    from cpd_viewer.featuresets import FeatureSetError, feature_vector

    if not result.ok:
        return FeatureOutcome(None, result.failed_stage or "unknown", result.error or "")
    try:
        return FeatureOutcome(np.asarray(feature_vector(feature_set, result, template), np.float64))
    except FeatureSetError as err:
        return FeatureOutcome(None, feature_set, str(err))
    except (ValueError, np.linalg.LinAlgError) as err:  # a degenerate scan must not stop a batch
        return FeatureOutcome(None, feature_set, f"{type(err).__name__}: {err}")


# -- feature extraction in worker processes ---------------------------------------------------

_TEMPLATES: dict[str, Any] = {}


def _extract_worker(path: str, units: str, template_dir: str | None, cfg_json: str,
                    feature_set: str = "cpd") -> tuple[FeatureOutcome, FeatureOutcome, dict]:
    """Run the pipeline on one file (in a worker process).

    Returns:
        (the CPD vector's outcome, the feature set's outcome, a small stage summary).
    """
    from cpd_viewer.io import load_scan
    from cpd_viewer.pipeline import run_pipeline
    from cpd_viewer.template import load_template

    key = template_dir or ""
    if key not in _TEMPLATES:
        _TEMPLATES[key] = load_template(template_dir)
    cfg = config_from_dict(json.loads(cfg_json))
    try:
        scan = load_scan(path, units=units)
    except ScanLoadError as err:
        failed = FeatureOutcome(None, "load", str(err))
        return failed, failed, {}
    res = run_pipeline(scan, _TEMPLATES[key], cfg)
    cpd = feature_set_outcome(res, _TEMPLATES[key], "cpd")
    fs = cpd if feature_set == "cpd" else feature_set_outcome(res, _TEMPLATES[key], feature_set)
    return cpd, fs, _small_summary(res)


def _cache_entries(sha: str, keys: tuple[str, str], outcomes: tuple[FeatureOutcome, FeatureOutcome],
                   summary: dict[str, Any]) -> list[CacheEntry]:
    """Cache entries of one scan: the CPD vector and the feature set's (one when they share a key)."""
    out = []
    for key, o in dict(zip(keys, outcomes)).items():
        if o.ok:
            out.append(CacheEntry(sha, key, np.asarray(o.vector, np.float32), summary))
        else:
            out.append(CacheEntry(sha, key, None, summary, o.stage or "unknown", o.message or ""))
    return out


def _status(scan_id: int, o: FeatureOutcome) -> tuple[int, bool, str | None, str | None]:
    """A ``LabelStore.put_stage_statuses`` row."""
    return (int(scan_id), True, None, None) if o.ok else (int(scan_id), False, o.stage or "unknown", o.message)


def _small_summary(res: PipelineResult) -> dict[str, Any]:
    out: dict[str, Any] = {"status": res.stage_status()}
    if res.registration is not None:
        out["fitness"] = float(res.registration.fitness)
        out["rmse_mm"] = float(res.registration.rmse) if math.isfinite(res.registration.rmse) else None
    if res.crop is not None:
        out["rod_points"] = int(len(res.crop.rod_points))
    return out


# -- the workspace ----------------------------------------------------------------------------


class Workspace:
    """A workspace directory: store, feature cache, scans, models and settings.

    Thread-safe for the app's use: the store and cache lock themselves; the model cache and
    settings are guarded here.
    """

    def __init__(self, root: str | os.PathLike[str], settings: Settings) -> None:
        self.root = Path(root).resolve()
        self.settings = settings
        self.store = LabelStore.in_workspace(self.root)
        self.cache = FeatureCache(self.features_dir)
        self._lock = threading.RLock()
        self._template: Template | None = None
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
    ) -> Workspace:
        """Create a workspace (or open the existing one at ``root``, unchanged).

        Args:
            features: The model's feature set (``FEATURE_SET_INFO``).
        """
        rootp = Path(root)
        if (rootp / SETTINGS_FILE).exists():
            return cls.open(rootp)
        if features not in FEATURE_SET_INFO:
            raise WorkspaceError(f"unknown feature set {features!r}; known: {', '.join(FEATURE_SET_INFO)}")
        if rootp.exists() and not rootp.is_dir():
            raise WorkspaceError(f"{rootp}: exists and is not a directory")
        rootp.mkdir(parents=True, exist_ok=True)
        for sub in ("scans", "models", "features"):
            (rootp / sub).mkdir(exist_ok=True)
        tpl = None if template is None else str(Path(template).resolve())
        settings = Settings(template=tpl, pipeline=cfg or PipelineConfig(), training=training or TrainingSettings(),
                            name=rootp.resolve().name, template_fingerprint=template_fingerprint(tpl),
                            model_features=features)
        _write_json_atomic(rootp / SETTINGS_FILE, settings.to_json())
        return cls(rootp, settings)

    @classmethod
    def open(cls, root: str | os.PathLike[str]) -> Workspace:
        rootp = Path(root)
        f = rootp / SETTINGS_FILE
        if not f.is_file():
            raise WorkspaceError(f"{rootp}: not a cpd_viewer workspace (no {SETTINGS_FILE}); create one with `cpd-viewer init {rootp}`")
        try:
            data = json.loads(f.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise WorkspaceError(f"{f}: not valid JSON ({err})") from err
        for sub in ("scans", "models", "features"):
            (rootp / sub).mkdir(exist_ok=True)
        return cls(rootp, Settings.from_json(data, str(f)))

    @staticmethod
    def exists(root: str | os.PathLike[str]) -> bool:
        return (Path(root) / SETTINGS_FILE).is_file()

    def close(self) -> None:
        self.store.close()
        self.cache.close()

    # -- paths and settings ----------------------------------------------------------------
    @property
    def scans_dir(self) -> Path:
        return self.root / "scans"

    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    @property
    def features_dir(self) -> Path:
        return self.root / "features"

    @property
    def cfg(self) -> PipelineConfig:
        """The workspace's pipeline config: features, training and suggestions use it."""
        return self.settings.pipeline

    @property
    def config_hash(self) -> str:
        return config_hash(self.cfg)

    def set_config(self, cfg: PipelineConfig) -> None:
        """Make ``cfg`` the workspace config (features are recomputed under it on demand)."""
        with self._lock:
            self.settings = replace(self.settings, pipeline=cfg)
            _write_json_atomic(self.root / SETTINGS_FILE, self.settings.to_json())
            self._models.clear()
        self.store.put_config(cfg)
        self._activate_compatible()

    def _activate_compatible(self) -> ModelRecord | None:
        """Make the newest model of the current feature set and config the active one (or none)."""
        usable = self.compatible_models()
        rec = usable[-1] if usable else None
        cur = self.store.get_active_model()
        if cur is not None and self.incompatibility(cur) is None:
            return cur  # the user's choice among usable versions stays
        if cur is not None or rec is not None:
            self.store.set_active_model(None if rec is None else rec.version)
        return rec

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
        if name not in FEATURE_SET_INFO:
            raise WorkspaceError(f"unknown feature set {name!r}; known: {', '.join(FEATURE_SET_INFO)}")
        with self._lock:
            self.settings = replace(self.settings, model_features=name)
            _write_json_atomic(self.root / SETTINGS_FILE, self.settings.to_json())
        return self._activate_compatible()

    # -- model compatibility -----------------------------------------------------------------
    @staticmethod
    def model_feature_set(rec: ModelRecord) -> str:
        """The feature set a registered model was trained on ('cpd' for models older than the setting)."""
        return str((rec.metrics or {}).get("feature_set") or LEGACY_FEATURES)

    def incompatibility(self, rec: ModelRecord) -> str | None:
        """Why a registered model cannot serve this workspace now (None when it can)."""
        fs = self.model_feature_set(rec)
        if fs != self.model_features:
            return (f"model v{rec.version} was trained on feature set {fs!r}, the workspace uses "
                    f"{self.model_features!r}: retrain, or switch the feature set to {fs!r}")
        if rec.config_hash != self.config_hash:
            return (f"model v{rec.version} was trained under pipeline config {rec.config_hash}, the workspace "
                    f"config is {self.config_hash}: retrain, or switch back to that config")
        return None

    def compatible_models(self) -> list[ModelRecord]:
        """Registered models of the workspace's feature set and config, oldest first."""
        return [r for r in self.store.list_models() if self.incompatibility(r) is None]

    def active_model(self) -> ModelRecord | None:
        """The active model when it fits the workspace's feature set and config, else None."""
        rec = self.store.get_active_model()
        return rec if rec is not None and self.incompatibility(rec) is None else None

    @property
    def template_dir(self) -> str | None:
        t = self.settings.template
        if t is None:
            return None
        p = Path(t)
        return str(p if p.is_absolute() else self.root / p)

    @property
    def template_changed(self) -> bool:
        """True when the template's files differ from those the workspace was made with."""
        fp = self.settings.template_fingerprint
        return fp is not None and fp != template_fingerprint(self.template_dir)

    @property
    def template(self) -> Template:
        with self._lock:
            if self._template is None:
                from cpd_viewer.template import load_template

                self._template = load_template(self.template_dir)
            return self._template

    # -- scans -----------------------------------------------------------------------------
    def scan_path(self, scan_id: int) -> Path:
        s = self.store.get_scan(scan_id)
        if s is None:
            raise WorkspaceError(f"{self.root}: no scan with id {scan_id}")
        return self.store.resolve(s.path)

    def load_scan(self, scan_id: int) -> Scan:
        """Read a scan's file (a few recent ones are kept in memory)."""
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
            while len(self._scan_order) > 4:
                self._scan_cache.pop(self._scan_order.pop(0), None)
        return scan

    def _copy_in(self, src: Path, sha: str) -> str:
        """Copy a scan file into scans/ (keeping its name unless taken by other content)."""
        dest = self.scans_dir / src.name
        if dest.exists() and sha256_file(dest) != sha:
            dest = self.scans_dir / f"{src.stem}-{sha[:8]}{src.suffix}"
        if not dest.exists():
            with atomic_path(dest) as tmp:
                shutil.copyfile(src, tmp)
        return str(dest.relative_to(self.root))

    def _register_file(
        self,
        path: Path,
        *,
        copy: bool,
        units: str = "auto",
        fastener_id: str | None = None,
        source: str | None = None,
        meta: dict[str, Any] | None = None,
    ) -> tuple[int, bool]:
        """Validate (load), copy and register one file. Returns (scan id, newly added)."""
        from cpd_viewer.io import load_scan

        sha = sha256_file(path)
        found = self.store.scan_by_sha256(sha)
        if found is not None:
            return found.id, False
        scan = load_scan(path, units=units)  # raises ScanLoadError with one line
        if copy and not path.resolve().is_relative_to(self.scans_dir):
            rel = self._copy_in(path, sha)
        elif path.resolve().is_relative_to(self.root):
            rel = str(path.resolve().relative_to(self.root))  # already inside: keep it relative
        else:
            rel = str(path.resolve())
        sid = self.store.add_scan(
            rel, sha, fastener_id=fastener_id or _guess_fastener(path), fastener_type=self.template.name,
            units=None if units == "auto" else units, n_points=scan.n_points, source=source, meta=meta or {},
        )
        return sid, True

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
        res = ImportResult()
        files: list[Path] = []
        for p in map(Path, paths):
            if p.is_dir():
                files += sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in SCAN_SUFFIXES
                                and q.name != "manifest.csv")
            elif p.exists():
                files.append(p)
            else:
                res.errors.append(f"{p}: no such file or directory")
        source = source or f"import {time.strftime('%Y-%m-%d %H:%M')}"
        for f in files:
            try:
                sid, new = self._register_file(f, copy=copy, units=units, source=source)
            except (CpdError, OSError) as err:
                res.errors.append(str(err) if isinstance(err, CpdError) else f"{f}: {err}")
                continue
            (res.added if new else res.existing).append(sid)
        return res

    def import_upload(self, filename: str, content: bytes) -> ImportResult:
        """Import one file uploaded through the browser (written to scans/ first)."""
        name = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(filename).name) or "upload.ply"
        with tempfile.TemporaryDirectory(dir=self.root) as tmpd:
            tmp = Path(tmpd) / name
            tmp.write_bytes(content)
            return self.import_paths([tmp], copy=True, source=f"upload {name}")

    def import_manifest(
        self,
        manifest: str | os.PathLike[str],
        *,
        copy: bool = True,
        label: bool | Callable[[dict[str, str]], bool] = True,
        annotator: str = SYNTHETIC_ANNOTATOR,
    ) -> ImportResult:
        """Import the scans a manifest CSV lists, with their labels (the synth manifest format).

        Columns: ``scan`` (or ``path``; relative to the manifest's folder), ``fastener_id``,
        ``angle_deg``, ``direction`` (tighten/tightening/loosen/loosening); the other columns
        (``state``, ``repeat``, truth such as bolt travel, arch gap, pose) are kept as scan metadata.

        Args:
            label: Write labels from ``angle_deg``/``direction``: True, False, or a per-row predicate
                (the demo labels some fasteners and leaves the others for the annotator).
            annotator: Recorded on those labels.
        """
        mpath = Path(manifest)
        try:
            with open(mpath, newline="", encoding="utf-8") as fh:
                rows = list(csv.DictReader(fh))
        except (OSError, UnicodeDecodeError, csv.Error) as err:
            raise WorkspaceError(f"{mpath}: cannot read manifest ({err})") from err
        if rows and not ({"scan", "path"} & set(rows[0])):
            raise WorkspaceError(f"{mpath}: a manifest needs a 'scan' (or 'path') column")
        res = ImportResult()
        source = f"manifest {mpath.name}"
        for line, row in enumerate(rows, start=2):
            rel = row.get("scan") or row.get("path") or ""
            f = Path(rel) if Path(rel).is_absolute() else mpath.parent / rel
            meta = {k: _num(v) for k, v in row.items() if k not in ("scan", "path") and v not in (None, "")}
            if "angle_deg" in meta:
                meta.setdefault("true_angle_deg", meta["angle_deg"])
            if row.get("direction"):
                meta["true_direction"] = _direction(row["direction"])
            try:
                sid, new = self._register_file(f, copy=copy, fastener_id=row.get("fastener_id") or None,
                                               source=source, meta=meta)
            except (CpdError, OSError) as err:
                res.errors.append(f"{mpath}:{line}: {err}")
                continue
            (res.added if new else res.existing).append(sid)
            want = label(row) if callable(label) else label
            if want and row.get("angle_deg") not in (None, ""):
                try:
                    angle = _nearest_state(float(row["angle_deg"]))
                    direction = _direction(row.get("direction") or "tighten")
                except ValueError as err:
                    res.errors.append(f"{mpath}:{line}: {err}")
                    continue
                cur = self.store.current_label(sid)
                if cur is None or (cur.angle_deg, cur.direction) != (angle, direction):
                    self.store.add_label(sid, angle, direction, annotator, IMPORTED_CONFIG, note=f"from {mpath.name}")
                    res.labelled += 1
        return res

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
            outcome: The model feature set's vector of ``result`` when the caller has it
                (``feature_set_outcome``); computed here when None.
        """
        if result.config_hash != self.config_hash:
            return
        s = self.store.get_scan(scan_id)
        if s is None:
            return
        fs = self.model_features
        keys = (self.config_hash, self.feature_key)
        cpd = feature_set_outcome(result, self.template, "cpd")
        if outcome is None:
            outcome = cpd if fs == "cpd" else feature_set_outcome(result, self.template, fs)
        self.cache.put_many(_cache_entries(s.sha256, keys, (cpd, outcome), _small_summary(result)))
        self.store.put_stage_statuses(self.config_hash, [_status(scan_id, cpd)])
        if keys[1] != keys[0]:
            self.store.put_stage_statuses(keys[1], [_status(scan_id, outcome)])

    def compute_features(
        self,
        scan_ids: Sequence[int] | None = None,
        *,
        workers: int | None = None,
        progress: Callable[[int, int], None] | None = None,
        cancel: threading.Event | None = None,
    ) -> FeaturesReport:
        """Features (via the cache) for the given scans (default: all), missing ones computed.

        Each run of the pipeline caches two vectors: the CPD vector under the config hash and
        the model's feature set under ``feature_key`` (one entry when the set is 'cpd'). A scan
        whose feature set cannot be computed is cached as a failure and its stage status
        recorded (the browser's "a stage failed" filter; excluded from training).

        Args:
            workers: processes (default: both cores, ``min(2, os.cpu_count())``); 1 runs in-process.
            progress: called with (done, total).
        """
        h, fk, fs = self.config_hash, self.feature_key, self.model_features
        ids = list(scan_ids) if scan_ids is not None else self.store.scan_ids("all")
        recs = {i: self.store.get_scan(i) for i in ids}
        recs = {i: r for i, r in recs.items() if r is not None}
        shas = [r.sha256 for r in recs.values()]
        missing = set(self.cache.missing(shas, h)) | set(self.cache.missing(shas, fk))
        todo = [i for i, r in recs.items() if r.sha256 in missing]
        rep = FeaturesReport(cached=len(recs) - len(todo))
        total = len(todo)
        if progress:
            progress(0, total)
        if todo:
            cfg_json = json.dumps(config_to_dict(self.cfg))
            args = [(str(self.store.resolve(recs[i].path)), recs[i].units or "auto", self.template_dir, cfg_json, fs)
                    for i in todo]
            n_workers = workers or min(2, os.cpu_count() or 1)
            statuses: dict[str, list[tuple[int, bool, str | None, str | None]]] = {h: [], fk: []}

            def take(i: int, out: tuple[FeatureOutcome, FeatureOutcome, dict]) -> None:
                cpd, fso, summary = out
                self.cache.put_many(_cache_entries(recs[i].sha256, (h, fk), (cpd, fso), summary))
                statuses[h].append(_status(i, cpd))
                if fk != h:
                    statuses[fk].append(_status(i, fso))
                if fso.ok:
                    rep.computed += 1
                else:
                    rep.failed += 1
                    rep.failed_stages[fso.stage or "unknown"] = rep.failed_stages.get(fso.stage or "unknown", 0) + 1
                if progress:
                    progress(rep.computed + rep.failed, total)

            if n_workers <= 1 or len(todo) <= 1:
                for i, a in zip(todo, args):
                    if cancel is not None and cancel.is_set():
                        break
                    take(i, _extract_worker(*a))
            else:
                import multiprocessing as mp

                with ProcessPoolExecutor(max_workers=n_workers, mp_context=mp.get_context("spawn")) as ex:
                    futs = {ex.submit(_extract_worker, *a): i for i, a in zip(todo, args)}
                    for fut in as_completed(futs):
                        i = futs[fut]
                        try:
                            take(i, fut.result())
                        except Exception as err:  # noqa: BLE001 - a crashed worker is one failed scan
                            rep.errors.append(f"scan {i}: {type(err).__name__}: {err}")
                        if cancel is not None and cancel.is_set():
                            for f in futs:
                                f.cancel()
                            break
            for key, st in statuses.items():
                if st:
                    self.store.put_stage_statuses(key, st)
        for key in {h, fk}:
            self.store.sync_from_cache(self.cache, key)
        return rep

    # -- models ----------------------------------------------------------------------------
    def training_arrays(self):
        """``LabelStore.training_arrays`` of the model's feature set under the workspace config."""
        return self.store.training_arrays(self.feature_key, self.cache)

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
        from cpd_viewer.model import load_model, read_metadata

        p = Path(rec.path)
        p = p if p.is_absolute() else self.root / p
        meta = read_metadata(p)
        extra = meta.get("metadata") or {}
        fs = extra.get("feature_set", LEGACY_FEATURES)
        if fs != self.model_features:
            raise ModelError(f"{p}: trained on feature set {fs!r}, the workspace uses {self.model_features!r}")
        # A 'cpd' model records its pipeline config natively; the others beside it (see retrain).
        expected = self.config_hash if meta.get("config_hash") is not None else None
        if expected is None and extra.get("pipeline_config_hash") != self.config_hash:
            raise ModelError(f"{p}: trained under pipeline config {extra.get('pipeline_config_hash') or '(none recorded)'}, "
                             f"the workspace config is {self.config_hash}; retrain")
        model = load_model(p, expected_config_hash=expected)
        with self._lock:
            self._models[rec.version] = model  # type: ignore[assignment]
        return model  # type: ignore[return-value]

    def suggestion(self, scan_id: int, features: np.ndarray | None = None) -> Suggestion | None:
        """The active model's estimate: stored prediction, else computed from ``features`` (the
        model feature set's vector; the cached one when None). None without a usable model."""
        rec = self.active_model()
        if rec is None:
            return None
        pred = self.store.get_prediction(scan_id, rec.version)
        if pred is not None:
            return Suggestion(pred.angle_deg, pred.std_deg, rec.version)
        if features is None:
            features = self.features_of(scan_id)
        if features is None:
            return None
        try:
            model = self.load_model(rec.version)
        except ModelError as err:
            log.warning("%s", err)
            return None
        if model is None or model.n_features_in_ != len(features):
            return None
        mean, std = model.predict_with_uncertainty(np.asarray(features, np.float64))
        self.store.put_predictions(rec.version, [(scan_id, float(mean), float(std))])
        return Suggestion(float(mean), float(std), rec.version)

    def predict_all(self, version: int | None = None) -> int:
        """Store predictions of a model for every scan with cached features; returns how many."""
        rec = self.store.get_active_model() if version is None else self.store.get_model(version)
        if rec is None:
            return 0
        model = self.load_model(rec.version)
        if model is None:
            return 0
        scans = self.store.list_scans("all")
        m = self.cache.load_matrix([r.scan.sha256 for r in scans], self.feature_key)
        if not len(m.sha256) or m.X.shape[1] != model.n_features_in_:
            return 0
        by_sha = {r.scan.sha256: r.scan.id for r in scans}
        mean, std = model.predict_with_uncertainty(m.X.astype(np.float64))
        return self.store.put_predictions(rec.version, [(by_sha[s], float(a), float(b)) for s, a, b in zip(m.sha256, mean, std)])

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
        labels -> saved to models/, registered as a new version, made active -> predictions for
        every scan with features (the uncertainty queue).

        Raises:
            WorkspaceError: too few labels (a message a person can act on).
            TrainingCancelled: ``cancel`` was set.
        """
        from cpd_viewer.evaluation import compute_metrics, grouped_kfold
        from cpd_viewer.model import AngleRegressor, EnsembleRegressor, TrainingCancelled

        st = settings or self.settings.training
        t0 = time.perf_counter()

        def report(phase: str, frac: float, msg: str, info: Any = None) -> None:
            if progress is not None:
                progress(Progress(phase, float(min(max(frac, 0.0), 1.0)), msg, info))

        def check_cancel() -> None:
            if cancel is not None and cancel.is_set():
                raise TrainingCancelled("retrain cancelled")

        # 1. Features of the labelled scans (5 % of the bar).
        fs = self.model_features
        labelled = [r.scan_id for r in self.store.training_set(self.feature_key)]
        if len(labelled) < 2:
            raise WorkspaceError(f"need at least 2 labelled scans to train, have {len(labelled)}")
        report("features", 0.0, f"features for {len(labelled)} labelled scans")
        self.compute_features(labelled, progress=lambda d, n: report("features", 0.05 * d / max(n, 1),
                                                                     f"features {d}/{n}"), cancel=cancel)
        check_cancel()
        if fs != self.model_features:
            raise WorkspaceError(f"the feature set changed to {self.model_features!r} during the retrain; retrain again")
        ta = self.training_arrays()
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

        base = AngleRegressor(n_hidden=st.hidden_units(fs), trainer=st.trainer, max_iter=st.max_iter, seed=st.seed)
        n_groups = len(np.unique(groups))
        folds = grouped_kfold(groups, min(st.cv_folds, n_groups), seed=st.seed) if n_groups >= 2 else []
        cv_work = len(folds) * st.cv_members
        total_work = cv_work + st.n_members
        done = [0.0]

        def cb_for(phase: str, base_done: float, label: str) -> Callable[[TrainInfo], bool]:
            def cb(info: TrainInfo) -> bool:
                if cancel is not None and cancel.is_set():
                    return False
                units = base_done + info.progress * info.n_members
                report(phase, 0.05 + 0.9 * units / max(total_work, 1), label, info)
                return True
            return cb

        # 2. Fastener-grouped CV: out-of-fold predictions.
        y_cv = np.full(n, np.nan)
        for fi, (tr, te) in enumerate(folds):
            check_cancel()
            if len(np.unique(y[tr])) < 2 or len(tr) < 2:
                continue
            m = EnsembleRegressor(base, n_members=st.cv_members, seed=st.seed + fi)
            m.fit(X[tr], y[tr], groups=_groups_or_none(groups[tr]), callback=cb_for("cv", done[0], f"cross-validation fold {fi + 1}/{len(folds)}"))
            y_cv[te] = m.predict(X[te])
            done[0] += st.cv_members
        pitch = float(self.template.thread_pitch_mm)
        ok = np.isfinite(y_cv)
        cv = compute_metrics(y[ok], y_cv[ok], pitch_mm=pitch).to_dict() if ok.any() else None

        # 3. The final ensemble on every label.
        check_cancel()
        model = EnsembleRegressor(base, n_members=st.n_members, seed=st.seed)
        model.fit(X, y, groups=_groups_or_none(groups), callback=cb_for("final", done[0], f"final ensemble ({st.n_members} nets)"))
        check_cancel()
        fitted = model.predict(X)
        train = compute_metrics(y, fitted, pitch_mm=pitch).to_dict()
        metrics = {
            "cv": cv,
            "cv_folds": len(folds),
            "cv_scans": int(ok.sum()),
            "train": train,
            "n_labels": n,
            "n_fasteners": int(n_groups),
            "states": states,
            "excluded": len(ta.excluded),
            "trainer": st.trainer,
            "n_members": st.n_members,
            "n_hidden": st.hidden_units(fs),
            "feature_set": fs,
            "feature_key": self.feature_key,
            "p": int(X.shape[1]),
            "k": int(self.cfg.normals.k),
            "cv_predictions": {  # for the parity plot of this version
                "scan_id": [int(i) for i in ta.scan_ids],
                "group": [str(g) for g in groups],
                "y_true": [float(v) for v in y],
                "y_cv": [None if not np.isfinite(v) else round(float(v), 4) for v in y_cv],
            },
        }
        report("final", 0.96, "saving the model")
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = self.models_dir / f"model-{stamp}-{ta.training_set_id[:8]}.pt"
        i = 1
        while path.exists():
            path = self.models_dir / f"model-{stamp}-{ta.training_set_id[:8]}-{i}.pt"
            i += 1
        meta: dict[str, Any] = {"metrics": {"cv": cv}, "workspace": self.settings.name, "feature_set": fs,
                                "feature_key": self.feature_key}
        if fs == "cpd":
            model.save(path, config=self.cfg, metadata=meta)
        else:  # the model file's config check wants features.p inputs: record the config beside it
            meta.update(pipeline_config=config_to_dict(self.cfg), pipeline_config_hash=self.config_hash)
            model.save(path, metadata=meta)
        version = self.store.register_model(
            config_hash=self.config_hash, trainer=st.trainer, n_labels=n, metrics=metrics,
            path=str(path.relative_to(self.root)), training_set_id=ta.training_set_id,
            activate=fs == self.model_features,
        )
        with self._lock:
            self._models[version] = model
        # 4. Predictions for every scan with features (the uncertainty queue).
        report("predict", 0.98, "predicting every scan")
        self.predict_all(version)
        report("done", 1.0, f"model v{version} ready")
        return RetrainResult(version, metrics, y.copy(), y_cv, groups.copy(), ta.scan_ids.copy(), n, path,
                             dict(ta.excluded), time.perf_counter() - t0)

    # -- the "next most useful scan" queue -------------------------------------------------
    def next_useful(self, *, exclude: Iterable[int] = (), min_per_state: int = 2) -> int | None:
        """The unlabelled scan whose label would help the model most.

        With a model: until every state holds ``min_per_state`` labels, the scan predicted nearest
        to the least-covered state (cold start covering every state); then the most uncertain
        (largest ensemble spread). Without a model: the unlabelled scan whose feature summary
        (median projection distance, which falls monotonically with the bolt angle) is farthest
        from every labelled one: a spread over the whole range of states. Scans without features
        come last, round-robin over fasteners.
        """
        skip = set(exclude)
        rows = [r for r in self.store.list_scans(ScanFilter.preset("queue")) if r.scan.id not in skip]
        if not rows:
            return None
        counts = self.store.counts().per_state
        rec = self.active_model()
        if rec is not None:
            preds = [r for r in rows if r.prediction is not None]
            if preds:
                lacking = [a for a in ANGLES_DEG if counts[a] < min_per_state]
                if lacking:
                    target = min(lacking, key=lambda a: (counts[a], a))
                    best = min(preds, key=lambda r: (abs(r.prediction.angle_deg - target), r.scan.id))
                    if abs(best.prediction.angle_deg - target) <= 45:
                        return best.scan.id
                return max(preds, key=lambda r: (r.prediction.std_deg or 0.0, -r.scan.id)).scan.id
        # Cold start: spread over the feature summary.
        h = self.config_hash
        all_rows = self.store.list_scans("all")
        entries = self.cache.get_many([r.scan.sha256 for r in all_rows], h)

        def summary(sha: str) -> float | None:
            e = entries.get(sha)
            return None if e is None or not e.ok else float(np.median(e.features))

        have = [summary(r.scan.sha256) for r in all_rows if r.label is not None]
        have = [v for v in have if v is not None]
        cand = [(r, summary(r.scan.sha256)) for r in rows]
        with_f = [(r, v) for r, v in cand if v is not None]
        if with_f:
            if not have:
                vals = np.array([v for _, v in with_f])
                mid = float(np.median(vals))  # start mid-range, then the farthest-point rule spreads out
                return min(with_f, key=lambda rv: (abs(rv[1] - mid), rv[0].scan.id))[0].scan.id
            return max(with_f, key=lambda rv: (min(abs(rv[1] - h_) for h_ in have), -rv[0].scan.id))[0].scan.id
        # No features at all: alternate fasteners, in import order.
        labelled_per_fastener: dict[str | None, int] = {}
        for r in all_rows:
            if r.label is not None:
                labelled_per_fastener[r.scan.fastener_id] = labelled_per_fastener.get(r.scan.fastener_id, 0) + 1
        return min(rows, key=lambda r: (labelled_per_fastener.get(r.scan.fastener_id, 0), r.scan.id)).scan.id

    # -- export ----------------------------------------------------------------------------
    def export_labels_csv(self, path: str | os.PathLike[str], *, include_unlabelled: bool = False) -> int:
        """Current labels with the CPD vector (workspace config) as CSV; returns the rows written."""
        return self.store.export_labels_csv(path, self.cache.lookup(self.config_hash), include_unlabelled=include_unlabelled)

    def export_labels_csv_bytes(self, *, include_unlabelled: bool = False) -> bytes:
        with tempfile.TemporaryDirectory(dir=self.root) as d:
            p = Path(d) / "labels.csv"
            self.export_labels_csv(p, include_unlabelled=include_unlabelled)
            return p.read_bytes()


# -- helpers ----------------------------------------------------------------------------------


def _groups_or_none(groups: np.ndarray) -> np.ndarray | None:
    """Fastener groups for the model's validation split, or None when there is only one fastener."""
    return groups if len(np.unique(groups)) >= 2 else None


def template_fingerprint(template_dir: str | os.PathLike[str] | None) -> str | None:
    """16 hex digits over a template directory's files (None when it cannot be read)."""
    import hashlib

    from cpd_viewer.template import DEFAULT_TEMPLATE_DIR

    root = Path(template_dir) if template_dir is not None else DEFAULT_TEMPLATE_DIR
    if root.suffix == ".json":
        root = root.parent
    h = hashlib.sha256()
    try:
        for f in sorted(p for p in root.iterdir() if p.is_file() and p.suffix in (".json", ".ply")):
            h.update(f.name.encode())
            h.update(hashlib.sha256(f.read_bytes()).digest())
    except OSError:
        return None
    return h.hexdigest()[:16]


def _num(v: str) -> Any:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return int(f) if f.is_integer() and re.fullmatch(r"-?\d+", v.strip()) else f


def _direction(v: str) -> str:
    s = str(v).strip().lower()
    if s in ("tighten", "tightening", "t", "+", "up"):
        return "tighten"
    if s in ("loosen", "loosening", "l", "-", "down"):
        return "loosen"
    raise ValueError(f"direction must be tighten or loosen, got {v!r}")


def _nearest_state(angle: float) -> int:
    a = min(ANGLES_DEG, key=lambda s: abs(s - angle))
    if abs(a - angle) > 22.5:
        raise ValueError(f"angle {angle} deg is not near one of the states {ANGLES_DEG}")
    return a


def _guess_fastener(path: Path) -> str | None:
    """A fastener id from a file name like ``f03_...`` or ``fastener-12_...`` (else None)."""
    m = re.match(r"^((?:f|fastener)[-_]?\d+)", path.stem, re.IGNORECASE)
    return m.group(1) if m else None


__all__ = [
    "DEFAULT_FEATURES",
    "FEATURE_SET_INFO",
    "FORMAT",
    "HIDDEN_UNITS",
    "FeatureOutcome",
    "FeaturesReport",
    "ImportResult",
    "Progress",
    "RetrainResult",
    "Settings",
    "Suggestion",
    "TrainingSettings",
    "Workspace",
    "WorkspaceError",
    "feature_key",
    "feature_set_outcome",
    "features_fingerprint",
]
