"""``workspace.json``: the workspace's settings, and the names every part of the workspace shares.

``workspace.json`` holds the format, the template path and fingerprint (and those of the other
fastener types: ``templates``, ``workspace.types``), the pipeline config, the model's feature set
and the training settings (``cpd_viewer.model.TrainingSettings``; files
written before the one settings class keep loading: ``hidden`` / ``members`` are read as
``n_hidden`` / ``n_members``). A file written before ``model_features`` existed is a CPD
workspace (``LEGACY_FEATURES``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cpd_viewer.atomic import write_json
from cpd_viewer.config import PipelineConfig, config_from_dict, config_to_dict
from cpd_viewer.errors import CpdError
from cpd_viewer.featuresets import WORKSPACE_FEATURE_SETS, base_feature_set, describe, hidden_units
from cpd_viewer.model.settings import TrainingSettings

FORMAT = "cpd_viewer.workspace/1"
SETTINGS_FILE = "workspace.json"
SUBDIRS = ("scans", "models", "features")
"""The directories of a workspace beside ``workspace.json`` and the labels database."""
SYNTHETIC_ANNOTATOR = "synthetic-truth"
"""Annotator of labels taken from a synthetic manifest's truth."""
IMPORTED_CONFIG = "imported"
"""Config hash recorded on labels that came from a file, not from someone looking at a pipeline."""

FEATURE_SET_INFO: dict[str, str] = {name: describe(name) for name in WORKSPACE_FEATURE_SETS}
"""The feature sets a workspace model can use, described (derived from ``cpd_viewer.featuresets``,
where each description sits beside its function)."""
DEFAULT_FEATURES = WORKSPACE_FEATURE_SETS[0]
"""Feature set of a new workspace ('gap-plus')."""
LEGACY_FEATURES = "cpd"
"""Feature set of a workspace.json written before the setting existed (its models are CPD models)."""
HIDDEN_UNITS: dict[str, int] = {name: hidden_units(name) for name in WORKSPACE_FEATURE_SETS}
"""Hidden units per feature set when ``TrainingSettings.n_hidden`` is None (``featuresets``)."""


class WorkspaceError(CpdError):
    """A workspace directory is missing, malformed, or an operation on it cannot proceed."""


def check_feature_set(name: str) -> str:
    """``name`` when it is a workspace feature set, else a ``WorkspaceError`` listing them."""
    if name not in FEATURE_SET_INFO:
        raise WorkspaceError(f"unknown feature set {name!r}; known: {', '.join(FEATURE_SET_INFO)}")
    return name


def feature_key(cfg_hash: str, feature_set: str) -> str:
    """The feature-cache key of a feature set's vectors under a pipeline config.

    'cpd' is the pipeline's own output, keyed by the config hash as it always was; the others
    add the set's name and ``features_fingerprint()``, so a change of the code that computes
    them (descriptors, feature sets, core stages) never serves a stale vector.

    Raises:
        WorkspaceError: Unknown feature set.
    """
    check_feature_set(feature_set)
    base = base_feature_set(feature_set)  # a reference-relative set caches its absolute base vectors
    return cfg_hash if base == "cpd" else f"{cfg_hash}/{base}/{features_fingerprint()}"


@functools.lru_cache(maxsize=1)
def features_fingerprint() -> str:
    """16 hex digits over the sources a feature-set vector depends on (read once per process)."""
    from cpd_viewer.provenance import feature_code_fingerprint

    try:
        return feature_code_fingerprint()
    except ValueError as err:  # pragma: no cover - a broken install
        raise WorkspaceError(f"cannot fingerprint the feature code: {err}") from err


def template_fingerprint(template_dir: str | os.PathLike[str] | None) -> str | None:
    """16 hex digits over a template directory's files (None when it cannot be read)."""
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


@dataclass(frozen=True)
class Settings:
    """The content of ``workspace.json``."""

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
    templates: dict[str, str | None] = field(default_factory=dict)
    """Fastener types other than the default one (``template``'s name) -> their template
    directory (``workspace.types``); each scan records its type."""
    template_fingerprints: dict[str, str | None] = field(default_factory=dict)
    """Fingerprints of ``templates`` when they were added."""

    def __post_init__(self) -> None:
        if self.model_features not in FEATURE_SET_INFO:
            raise ValueError(
                f"model_features must be one of {', '.join(FEATURE_SET_INFO)}, got {self.model_features!r}"
            )
        if not isinstance(self.templates, dict) or not all(isinstance(k, str) and k.strip() for k in self.templates):
            raise ValueError(f"templates must map fastener type names to template directories, got {self.templates!r}")

    def to_json(self) -> dict[str, Any]:
        """The ``workspace.json`` object."""
        return {
            "format": FORMAT,
            "name": self.name,
            "template": self.template,
            "pipeline": config_to_dict(self.pipeline),
            "model_features": self.model_features,
            "training": self.training.to_json(),
            "template_fingerprint": self.template_fingerprint,
            **(
                {"templates": dict(self.templates), "template_fingerprints": dict(self.template_fingerprints)}
                if self.templates
                else {}
            ),
        }

    @staticmethod
    def from_json(data: dict[str, Any], where: str) -> Settings:
        """Parse a ``workspace.json`` object (``where``: the file, for messages).

        Raises:
            WorkspaceError: Wrong format, or a field with a bad value (one line naming the file).
        """
        if data.get("format") != FORMAT:
            raise WorkspaceError(f"{where}: format is {data.get('format')!r}, expected {FORMAT!r}")
        try:
            return Settings(
                template=data.get("template"),
                pipeline=config_from_dict(data.get("pipeline") or {}),
                training=TrainingSettings.from_json(data.get("training")),
                name=str(data.get("name") or "workspace"),
                template_fingerprint=data.get("template_fingerprint"),
                model_features=str(data.get("model_features", LEGACY_FEATURES)),
                templates=dict(data.get("templates") or {}),
                template_fingerprints=dict(data.get("template_fingerprints") or {}),
            )
        except (TypeError, ValueError) as err:
            raise WorkspaceError(f"{where}: {err}") from err


def read_settings(root: str | os.PathLike[str]) -> Settings:
    """``root/workspace.json``.

    Raises:
        WorkspaceError: Not a workspace (no file), not JSON, or bad settings.
    """
    rootp = Path(root)
    f = rootp / SETTINGS_FILE
    if not f.is_file():
        raise WorkspaceError(
            f"{rootp}: not a cpd_viewer workspace (no {SETTINGS_FILE}); create one with `cpd-viewer init {rootp}`"
        )
    try:
        data = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise WorkspaceError(f"{f}: not valid JSON ({err})") from err
    if not isinstance(data, dict):
        raise WorkspaceError(f"{f}: not a JSON object")
    return Settings.from_json(data, str(f))


def write_settings(root: str | os.PathLike[str], settings: Settings) -> Path:
    """Write ``root/workspace.json`` atomically; returns its path."""
    return write_json(Path(root) / SETTINGS_FILE, settings.to_json(), indent=2)


__all__ = [
    "DEFAULT_FEATURES", "FEATURE_SET_INFO", "FORMAT", "HIDDEN_UNITS", "IMPORTED_CONFIG", "LEGACY_FEATURES",
    "SETTINGS_FILE", "SUBDIRS", "SYNTHETIC_ANNOTATOR", "Settings", "TrainingSettings", "WorkspaceError",
    "check_feature_set", "feature_key", "features_fingerprint", "read_settings", "template_fingerprint",
    "write_settings",
]  # fmt: skip
