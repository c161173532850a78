"""The angle regressor: the paper's 2-layer sigmoid net, its trainers, ensemble and model files.

The only package of cpd_viewer that imports torch (the CLI and GUI import it lazily).

    from cpd_viewer.model import AngleRegressor, EnsembleRegressor, load_model
    model = AngleRegressor(n_hidden=10, trainer="lm").fit(X, y_deg, groups=fastener_ids)
    model.predict(X_new)                      # degrees
    model.save("models/m.pt", config=cfg)     # m.pt (tensors) + m.json (metadata)
    model = load_model("models/m.pt", expected_config_hash=config_hash(cfg))
"""

from cpd_viewer.model.persist import load_model as load_model
from cpd_viewer.model.persist import read_metadata as read_metadata
from cpd_viewer.model.persist import sidecar_path as sidecar_path
from cpd_viewer.model.regressor import DEG_PER_STATE as DEG_PER_STATE
from cpd_viewer.model.regressor import AngleRegressor as AngleRegressor
from cpd_viewer.model.regressor import EnsembleRegressor as EnsembleRegressor
from cpd_viewer.model.regressor import angle_to_state as angle_to_state
from cpd_viewer.model.regressor import angle_to_travel_mm as angle_to_travel_mm
from cpd_viewer.model.trainers import TrainInfo as TrainInfo
from cpd_viewer.model.trainers import TrainingCancelled as TrainingCancelled

__all__ = [
    "DEG_PER_STATE",
    "AngleRegressor",
    "EnsembleRegressor",
    "TrainInfo",
    "TrainingCancelled",
    "angle_to_state",
    "angle_to_travel_mm",
    "load_model",
    "read_metadata",
    "sidecar_path",
]
