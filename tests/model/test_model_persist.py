"""Model files: round trip, the config-hash check, corrupt and truncated files, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import Problem

from cpd_viewer.config import FeaturesConfig, NormalsConfig, PipelineConfig, config_hash
from cpd_viewer.errors import ModelError, NotFittedError
from cpd_viewer.model import AngleRegressor, EnsembleRegressor, load_model, read_metadata


@pytest.fixture(scope="module")
def fitted(problem: Problem) -> AngleRegressor:
    return AngleRegressor(trainer="lbfgs", max_iter=20, seed=2).fit(problem.X, problem.y, groups=problem.groups)


@pytest.fixture
def cfg(problem: Problem) -> PipelineConfig:
    return PipelineConfig(features=FeaturesConfig(p=problem.X.shape[1]), normals=NormalsConfig(k=16))


def test_round_trip_gives_identical_predictions(
    fitted: AngleRegressor, problem: Problem, cfg: PipelineConfig, tmp_path: Path
) -> None:
    path = fitted.save(tmp_path / "m.pt", config=cfg, metadata={"note": "unit test", "metrics": {"cv_rmse_deg": 1.5}})
    assert path == tmp_path / "m.pt" and (tmp_path / "m.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.pt"]  # no temporary files left
    loaded = AngleRegressor.load(path, expected_config_hash=config_hash(cfg))
    np.testing.assert_array_equal(loaded.predict(problem.X_test), fitted.predict(problem.X_test))
    np.testing.assert_array_equal(
        loaded.predict(problem.X_test, backend="torch"), fitted.predict(problem.X_test, backend="torch")
    )
    assert loaded.get_params() == fitted.get_params()
    np.testing.assert_array_equal(loaded.mean_, fitted.mean_)
    meta = read_metadata(path)
    assert meta["kind"] == "AngleRegressor" and meta["p"] == 8 and meta["n"] == 10 and meta["k"] == 16
    assert meta["trainer"] == "lbfgs" and meta["hyperparameters"]["seed"] == 2
    assert meta["config_hash"] == config_hash(cfg) and meta["config"]["features"]["p"] == 8
    assert meta["training_set_id"] == fitted.training_set_id_ and len(meta["training_set_id"]) == 16
    assert meta["metrics"]["cv_rmse_deg"] == 1.5 and meta["metrics"]["n_iter"] == fitted.n_iter_
    assert meta["metadata"] == {"note": "unit test"}
    assert {"cpd_viewer", "torch", "numpy", "python"} <= set(meta["versions"]) and meta["created_at"].endswith("+00:00")
    assert len(meta["history"]) == fitted.n_iter_
    assert loaded.metadata_["model_id"] == meta["weights_sha256"][:16]


def test_weights_file_is_tensors_only(fitted: AngleRegressor, tmp_path: Path) -> None:
    fitted.save(tmp_path / "m.pt")
    state = torch.load(tmp_path / "m.pt", weights_only=True)
    assert isinstance(state, dict) and all(isinstance(v, torch.Tensor) for v in state.values())
    assert set(state) == {"W1", "b1", "W2", "b2", "x_mean", "x_std", "y_mean", "y_std"}


def test_wrong_config_hash_is_refused(fitted: AngleRegressor, cfg: PipelineConfig, tmp_path: Path) -> None:
    path = fitted.save(tmp_path / "m.pt", config=cfg)
    other = PipelineConfig(features=FeaturesConfig(p=8), normals=NormalsConfig(k=6))
    with pytest.raises(ModelError) as err:
        load_model(path, expected_config_hash=config_hash(other))
    msg = str(err.value)
    assert str(path) in msg and config_hash(cfg) in msg and config_hash(other) in msg and "\n" not in msg
    # saved without a config: refused when a hash is expected, accepted when none is
    bare = fitted.save(tmp_path / "bare.pt")
    with pytest.raises(ModelError, match="none recorded"):
        load_model(bare, expected_config_hash=config_hash(cfg))
    assert load_model(bare).n_features_in_ == 8


def test_save_refuses_config_with_other_p(fitted: AngleRegressor, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="features.p = 4000"):
        fitted.save(tmp_path / "m.pt", config=PipelineConfig())
    with pytest.raises(ValueError, match=".pt"):
        fitted.save(tmp_path / "m.model")
    with pytest.raises(NotFittedError):
        AngleRegressor().save(tmp_path / "u.pt")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_corrupt_weights_are_refused(fitted: AngleRegressor, tmp_path: Path, damage: str) -> None:
    path = fitted.save(tmp_path / "m.pt")
    blob = path.read_bytes()
    path.write_bytes({"garbage": b"not a zip" * 100, "truncated": blob[: len(blob) // 2], "empty": b""}[damage])
    with pytest.raises(ModelError) as err:
        load_model(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_corrupt_weights_with_matching_hash_are_refused(fitted: AngleRegressor, tmp_path: Path) -> None:
    """Even when the sidecar is edited to match, torch.load's failure becomes a one-line ModelError."""
    import hashlib

    path = fitted.save(tmp_path / "m.pt")
    path.write_bytes(b"\x00" * 64)
    meta = json.loads((tmp_path / "m.json").read_text())
    meta["weights_sha256"] = hashlib.sha256(b"\x00" * 64).hexdigest()
    (tmp_path / "m.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="corrupt model weights") as err:
        load_model(path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("damage", ["truncated", "not_json", "missing", "other_format"])
def test_corrupt_sidecar_is_refused(fitted: AngleRegressor, tmp_path: Path, damage: str) -> None:
    path = fitted.save(tmp_path / "m.pt")
    side = tmp_path / "m.json"
    text = side.read_text()
    if damage == "truncated":
        side.write_text(text[: len(text) // 2])
    elif damage == "not_json":
        side.write_bytes(b"\xff\xfe garbage")
    elif damage == "missing":
        side.unlink()
    else:
        side.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ModelError) as err:
        load_model(path)
    assert "m.json" in str(err.value) and "\n" not in str(err.value)


def test_missing_weights_and_inconsistent_shapes(fitted: AngleRegressor, tmp_path: Path) -> None:
    path = fitted.save(tmp_path / "m.pt")
    meta = json.loads((tmp_path / "m.json").read_text())
    meta["p"] = 9  # sidecar disagrees with the tensors
    (tmp_path / "m.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="inconsistent"):
        load_model(path)
    path.unlink()
    with pytest.raises(ModelError, match="not found"):
        load_model(path)


def test_ensemble_round_trip(problem: Problem, cfg: PipelineConfig, tmp_path: Path) -> None:
    ens = EnsembleRegressor(AngleRegressor(max_iter=5, n_hidden=4), n_members=3, seed=7).fit(problem.X, problem.y)
    path = ens.save(tmp_path / "ens.pt", config=cfg)
    loaded = load_model(path, expected_config_hash=config_hash(cfg))
    assert isinstance(loaded, EnsembleRegressor)
    a, sa = ens.predict_with_uncertainty(problem.X_test)
    b, sb = loaded.predict_with_uncertainty(problem.X_test)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(sa, sb)
    assert [m.seed for m in loaded.members_] == [m.seed for m in ens.members_]
    assert loaded.estimator.n_hidden == 4 and loaded.n_members == 3 and loaded.seed == 7
    meta = read_metadata(path)
    assert meta["kind"] == "EnsembleRegressor" and meta["n"] == 4 and meta["n_members"] == 3
    with pytest.raises(ModelError, match="EnsembleRegressor"):
        AngleRegressor.load(path)
    assert isinstance(EnsembleRegressor.load(path), EnsembleRegressor)


def test_resave_replaces_atomically(fitted: AngleRegressor, problem: Problem, tmp_path: Path) -> None:
    path = fitted.save(tmp_path / "m.pt")
    other = AngleRegressor(max_iter=3, seed=9).fit(problem.X, problem.y)
    other.save(path)
    np.testing.assert_array_equal(load_model(path).predict(problem.X_test), other.predict(problem.X_test))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.pt"]


def test_metadata_with_numpy_values_and_nan(fitted: AngleRegressor, tmp_path: Path) -> None:
    path = fitted.save(
        tmp_path / "m.pt",
        metadata={"metrics": {"cv": {"rmse_deg": np.float64(3.5), "bad": float("nan")}}, "ids": np.arange(3)},
    )
    meta = read_metadata(path)
    assert meta["metrics"]["cv"] == {"rmse_deg": 3.5, "bad": None} and meta["metadata"]["ids"] == [0, 1, 2]
    with pytest.raises(ValueError, match="JSON"):
        fitted.save(tmp_path / "n.pt", metadata={"obj": object()})
