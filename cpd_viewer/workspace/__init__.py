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

Modules (each takes the pieces it needs: store, cache, config; none takes a ``Workspace``):
``settings`` (workspace.json, feature-set names and keys), ``importing`` (files, uploads,
manifests), ``extraction`` (features through ``cpd_viewer.extraction``), ``training`` (CV and the
final ensemble), ``models`` (compatibility, model files, predictions), ``queue`` (the next most
useful scan), ``export`` (labels CSV), ``backup`` (backup and restore), ``core`` (``Workspace``).
"""

from cpd_viewer.io import SCAN_SUFFIXES as SCAN_SUFFIXES

from .backup import BackupReport as BackupReport
from .backup import backup_workspace as backup_workspace
from .backup import restore_workspace as restore_workspace
from .core import Workspace as Workspace
from .extraction import FeatureOutcome as FeatureOutcome
from .extraction import FeaturesReport as FeaturesReport
from .extraction import feature_set_outcome as feature_set_outcome
from .importing import ImportResult as ImportResult
from .importing import safe_upload_name as safe_upload_name
from .models import Suggestion as Suggestion
from .settings import DEFAULT_FEATURES as DEFAULT_FEATURES
from .settings import FEATURE_SET_INFO as FEATURE_SET_INFO
from .settings import FORMAT as FORMAT
from .settings import HIDDEN_UNITS as HIDDEN_UNITS
from .settings import IMPORTED_CONFIG as IMPORTED_CONFIG
from .settings import LEGACY_FEATURES as LEGACY_FEATURES
from .settings import SETTINGS_FILE as SETTINGS_FILE
from .settings import SYNTHETIC_ANNOTATOR as SYNTHETIC_ANNOTATOR
from .settings import Settings as Settings
from .settings import TrainingSettings as TrainingSettings
from .settings import WorkspaceError as WorkspaceError
from .settings import feature_key as feature_key
from .settings import features_fingerprint as features_fingerprint
from .settings import template_fingerprint as template_fingerprint
from .training import Progress as Progress
from .training import RetrainResult as RetrainResult

__all__ = [
    "DEFAULT_FEATURES", "FEATURE_SET_INFO", "FORMAT", "HIDDEN_UNITS", "IMPORTED_CONFIG", "LEGACY_FEATURES",
    "SCAN_SUFFIXES", "SETTINGS_FILE", "SYNTHETIC_ANNOTATOR", "BackupReport", "FeatureOutcome", "FeaturesReport",
    "ImportResult", "Progress", "RetrainResult", "Settings", "Suggestion", "TrainingSettings", "Workspace",
    "WorkspaceError", "backup_workspace", "feature_key", "feature_set_outcome", "features_fingerprint",
    "restore_workspace", "safe_upload_name", "template_fingerprint",
]  # fmt: skip
