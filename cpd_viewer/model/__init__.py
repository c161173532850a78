"""The angle regressor: the paper's 2-layer sigmoid net, its trainers, ensemble and model files.

The only package of cpd_viewer that imports torch (the CLI and GUI import it lazily). The names
below load on first use, so ``from cpd_viewer.model import TrainingSettings`` (or importing
``cpd_viewer.model.settings``) does not import torch.

    from cpd_viewer.model import AngleRegressor, EnsembleRegressor, load_model
    model = AngleRegressor(n_hidden=10, trainer="lm").fit(X, y_deg, groups=fastener_ids)
    model.predict(X_new)                      # degrees
    model.save("models/m.pt", config=cfg)     # m.pt (tensors) + m.json (metadata)
    model = load_model("models/m.pt", expected_config_hash=config_hash(cfg))

Modules: ``settings`` (``TrainingSettings``, ``build_net``: no torch), ``estimator`` (the shared
estimator API and units), ``regressor`` (``AngleRegressor``), ``ensemble``
(``EnsembleRegressor``), ``persist`` (model files), ``net``, ``trainers``, ``lm``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cpd_viewer.model.ensemble import EnsembleRegressor as EnsembleRegressor
    from cpd_viewer.model.estimator import DEG_PER_STATE as DEG_PER_STATE
    from cpd_viewer.model.estimator import angle_to_state as angle_to_state
    from cpd_viewer.model.estimator import angle_to_travel_mm as angle_to_travel_mm
    from cpd_viewer.model.persist import load_model as load_model
    from cpd_viewer.model.persist import read_metadata as read_metadata
    from cpd_viewer.model.persist import sidecar_path as sidecar_path
    from cpd_viewer.model.regressor import AngleRegressor as AngleRegressor
    from cpd_viewer.model.settings import TrainingSettings as TrainingSettings
    from cpd_viewer.model.settings import build_net as build_net
    from cpd_viewer.model.trainers import TrainInfo as TrainInfo
    from cpd_viewer.model.trainers import TrainingCancelled as TrainingCancelled

_WHERE = {
    "DEG_PER_STATE": "estimator",
    "AngleRegressor": "regressor",
    "EnsembleRegressor": "ensemble",
    "TrainInfo": "trainers",
    "TrainingCancelled": "trainers",
    "TrainingSettings": "settings",
    "angle_to_state": "estimator",
    "angle_to_travel_mm": "estimator",
    "build_net": "settings",
    "load_model": "persist",
    "read_metadata": "persist",
    "sidecar_path": "persist",
}

__all__ = sorted(_WHERE)  # noqa: PLE0605 - built from _WHERE so the lazy table and the public list cannot drift


def __getattr__(name: str) -> Any:
    """Load a public name from its module on first use (PEP 562)."""
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
