"""Model files: ``<name>.pt`` (tensors only) plus the ``<name>.json`` sidecar beside it.

``<name>.pt`` is ``torch.save`` of a flat ``dict[str, Tensor]`` (``W1, b1, W2, b2, x_mean, x_std,
y_mean, y_std``; an ensemble prefixes them ``members.<i>.``), read back with
``torch.load(..., weights_only=True)``: loading never unpickles code.

``<name>.json`` (schema ``cpd_viewer.model`` version 1)::

    format, format_version, kind ('AngleRegressor' | 'EnsembleRegressor'), model_id,
    weights_file, weights_sha256, created_at (UTC ISO 8601),
    hyperparameters (``get_params``; an ensemble's ``estimator`` nested), member_hyperparameters
    and member_seeds (ensemble),
    p (inputs), k (PCA neighbours, from the config), n (hidden units), trainer, n_members,
    config (the pipeline config dict), config_hash (``cpd_viewer.config.config_hash``),
    training_set_id, metrics, history (per-epoch losses), metadata (caller's extra fields),
    versions (cpd_viewer, python, torch, numpy)

Both files are written to a temporary name and ``os.replace``d, weights first; the sidecar's
``weights_sha256`` ties the pair, so a crash between the two replaces, a truncated or swapped
weights file is refused by ``load_model`` rather than silently mixed.
"""

from __future__ import annotations

import hashlib
import io
import json
import platform
from dataclasses import is_dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cpd_viewer import __version__
from cpd_viewer.atomic import write_bytes
from cpd_viewer.config import config_hash, config_to_dict
from cpd_viewer.errors import ModelError, one_line
from cpd_viewer.jsonable import jsonable
from cpd_viewer.model.ensemble import EnsembleRegressor
from cpd_viewer.model.regressor import AngleRegressor

FORMAT = "cpd_viewer.model"
FORMAT_VERSION = 1


def sidecar_path(path: str | Path) -> Path:
    """The JSON sidecar of a weights file: ``model.pt`` -> ``model.json``."""
    return Path(path).with_suffix(".json")


def _config_entry(config: Any) -> tuple[dict[str, Any] | None, str | None]:
    if config is None:
        return None, None
    if is_dataclass(config) and not isinstance(config, type):
        return config_to_dict(config), config_hash(config)
    if isinstance(config, dict):
        data = json.loads(json.dumps(config))
        return data, hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]
    raise ValueError(f"config must be a PipelineConfig (dataclass) or a dict, got {type(config).__name__}")


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, AngleRegressor):
        return value.get_params(deep=False)
    return jsonable(value)


def save_model(
    model: AngleRegressor | EnsembleRegressor,
    path: Path,
    *,
    config: Any = None,
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Implementation of ``AngleRegressor.save`` / ``EnsembleRegressor.save`` (see there)."""
    if path.suffix != ".pt":
        raise ValueError(f"{path}: a model file must end in .pt (the JSON sidecar goes beside it)")
    tensors = model.state_dict()  # raises NotFittedError first
    cfg_dict, cfg_hash = _config_entry(config)
    p = int(model.n_features_in_)
    if cfg_dict is not None:
        cfg_p = cfg_dict.get("features", {}).get("p")
        if cfg_p is not None and int(cfg_p) != p:
            raise ValueError(f"{path}: config features.p = {cfg_p} but the model has {p} inputs")
    try:
        extra = _jsonable(dict(metadata or {}))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: metadata is not JSON-serialisable ({err})") from None
    training_set_id = extra.pop("training_set_id", getattr(model, "training_set_id_", None))
    metrics = {**getattr(model, "metrics_", {}), **extra.pop("metrics", {})}

    if isinstance(model, EnsembleRegressor):
        member0 = model.members_[0]
        est = model.estimator
        hyper = {**model.get_params(deep=False), "estimator": None if est is None else est.get_params(deep=False)}
        member_hyper = member0.get_params(deep=False)
        member_hyper.pop("seed")
        kind_fields: dict[str, Any] = {
            "member_hyperparameters": member_hyper,
            "member_seeds": [m.seed for m in model.members_],
            "n_members": len(model.members_),
            "history": [m.__dict__.get("history_", []) for m in model.members_],
        }
    else:
        member0 = model
        hyper = model.get_params(deep=False)
        kind_fields = {"n_members": 1, "history": model.__dict__.get("history_", [])}

    buf = io.BytesIO()
    torch.save({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, buf)
    blob = buf.getvalue()
    sha = hashlib.sha256(blob).hexdigest()
    k = None if cfg_dict is None else cfg_dict.get("normals", {}).get("k")
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": type(model).__name__,
        "model_id": sha[:16],
        "weights_file": path.name,
        "weights_sha256": sha,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "hyperparameters": hyper,
        "p": p,
        "k": k,
        "n": int(member0.weights_["W1"].shape[0]),
        "trainer": member0.trainer,
        **kind_fields,
        "config": cfg_dict,
        "config_hash": cfg_hash,
        "training_set_id": training_set_id,
        "metrics": metrics,
        "metadata": extra,
        "versions": {
            "cpd_viewer": __version__,
            "python": platform.python_version(),
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
    }
    text = json.dumps(_jsonable(meta), indent=2, sort_keys=False, allow_nan=False) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes(path, blob)
    write_bytes(sidecar_path(path), text.encode())
    return path


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The sidecar JSON of ``path`` (``.pt`` or ``.json``), checked for format; ``ModelError`` if bad."""
    json_path = sidecar_path(path)
    try:
        text = json_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ModelError(f"{json_path}: model metadata file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ModelError(f"{json_path}: cannot read model metadata ({one_line(err)})") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as err:
        raise ModelError(f"{json_path}: corrupt model metadata ({one_line(err)})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelError(f"{json_path}: not a cpd_viewer model metadata file")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ModelError(
            f"{json_path}: model format version {meta.get('format_version')} is not supported "
            f"(expected {FORMAT_VERSION})"
        )
    for key in ("kind", "weights_sha256", "p", "n", "hyperparameters"):
        if key not in meta:
            raise ModelError(f"{json_path}: model metadata lacks {key!r}")
    return meta


def load_model(
    path: str | Path,
    expected_config_hash: str | None = None,
    *,
    expected_kind: type | None = None,
) -> AngleRegressor | EnsembleRegressor:
    """Read a model written by ``save``: ``AngleRegressor`` or ``EnsembleRegressor`` per its sidecar.

    Args:
        path: the ``.pt`` weights file (or its ``.json`` sidecar).
        expected_config_hash: the current pipeline ``config_hash``; a model saved for another
            config (or without one) is refused.
        expected_kind: refuse a file of another class (used by ``AngleRegressor.load``).

    Returns:
        The fitted estimator, with ``metadata_`` holding the sidecar dict.

    Raises:
        ModelError: missing, corrupt, truncated or mismatched files; wrong config hash; wrong kind.
            The message is one line naming the file.
    """
    path = Path(path)
    if path.suffix == ".json":
        path = path.with_suffix(".pt")
    meta = read_metadata(path)
    kinds = {"AngleRegressor": AngleRegressor, "EnsembleRegressor": EnsembleRegressor}
    kind = meta["kind"]
    if kind not in kinds:
        raise ModelError(f"{sidecar_path(path)}: unknown model kind {kind!r}")
    if expected_kind is not None and kinds[kind] is not expected_kind:
        raise ModelError(f"{path}: holds an {kind}, not an {expected_kind.__name__} (use cpd_viewer.model.load_model)")
    saved_hash = meta.get("config_hash")
    if expected_config_hash is not None and saved_hash != expected_config_hash:
        raise ModelError(
            f"{path}: model was trained for pipeline config {saved_hash or '(none recorded)'} but the current "
            f"config is {expected_config_hash}; retrain, or switch to the model's config"
        )
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise ModelError(f"{path}: model weights file not found") from None
    except OSError as err:
        raise ModelError(f"{path}: cannot read model weights ({one_line(err)})") from None
    if hashlib.sha256(blob).hexdigest() != meta["weights_sha256"]:
        raise ModelError(
            f"{path}: weights do not match {sidecar_path(path).name} (truncated, corrupt or replaced file)"
        )
    try:
        tensors = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure is a corrupt file
        raise ModelError(f"{path}: corrupt model weights ({one_line(err)})") from None
    if not isinstance(tensors, dict) or not all(isinstance(v, torch.Tensor) for v in tensors.values()):
        raise ModelError(f"{path}: model weights must be a dict of tensors")

    hyper = dict(meta["hyperparameters"])
    p, n = int(meta["p"]), int(meta["n"])
    try:
        if kind == "AngleRegressor":
            single = AngleRegressor(**hyper)
            if int(single.n_hidden) != n:
                raise ValueError(f"n_hidden {single.n_hidden} but n = {n}")
            model: AngleRegressor | EnsembleRegressor = single.load_state_dict(tensors, n_features=p)
        else:
            est_params = hyper.pop("estimator")
            member_params = dict(meta.get("member_hyperparameters") or {})
            seeds = list(meta.get("member_seeds") or [])
            if len(seeds) != int(meta.get("n_members", -1)):
                raise ValueError("member_seeds does not match n_members")
            if not seeds:
                raise ValueError("an ensemble without members")
            states = EnsembleRegressor.member_states(tensors, len(seeds))
            members = []
            for i, (seed, state) in enumerate(zip(seeds, states, strict=True)):
                member = AngleRegressor(**{**member_params, "seed": int(seed)})
                if int(member.n_hidden) != n:
                    raise ValueError(f"member {i}: n_hidden {member.n_hidden} but n = {n}")
                members.append(member.load_state_dict(state, n_features=p, where=f"members.{i}."))
            ensemble = EnsembleRegressor(None if est_params is None else AngleRegressor(**est_params), **hyper)
            model = ensemble.set_members(members)
    except (TypeError, ValueError) as err:
        raise ModelError(f"{path}: inconsistent model file ({one_line(err)})") from None
    model.metadata_ = meta
    model.training_set_id_ = meta.get("training_set_id")
    model.metrics_ = meta.get("metrics") or {}
    return model
