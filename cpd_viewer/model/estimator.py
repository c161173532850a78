"""The estimator plumbing ``AngleRegressor`` and ``EnsembleRegressor`` share, and the units.

Units: features as the pipeline gives them (sorted projection distances, mm); targets and
predictions are bolt angles in degrees (0 = fully loose ... 270 = state 7). ``predict_state`` maps
them to the paper's continuous states ``1 + angle / 45`` and ``predict_travel_mm`` to bolt travel
``pitch_mm * angle / 360``.
"""

from __future__ import annotations

import hashlib
import inspect
import math
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cpd_viewer.errors import NotFittedError
from cpd_viewer.model.net import FloatArray, FoldedNet
from cpd_viewer.model.settings import TRAINERS

DEG_PER_STATE = 45.0
"""Bolt rotation between two consecutive tightness states (degrees)."""

DEFAULT_MAX_ITER = {"lm": 100, "lbfgs": 1000, "adam": 300}
"""Epoch limit per trainer when ``max_iter`` is None. An LM epoch on 3,150 x 4000 costs ~0.25 s
(one or two N x N Cholesky factorisations), so 100 epochs keep a fit within ~30 s; MATLAB's
default is 1000, reached only when validation keeps improving."""
DEFAULT_PATIENCE = {"lm": 6, "lbfgs": 20, "adam": 20}
"""Early-stopping patience per trainer when ``patience`` is None (LM: MATLAB's ``max_fail = 6``)."""


def angle_to_state(angle_deg: npt.ArrayLike) -> FloatArray:
    """Continuous tightness state ``1 + angle / 45`` (0 deg -> 1, 270 deg -> 7); not clipped."""
    return 1.0 + np.asarray(angle_deg, dtype=np.float64) / DEG_PER_STATE


def angle_to_travel_mm(angle_deg: npt.ArrayLike, pitch_mm: float) -> FloatArray:
    """Bolt travel ``pitch_mm * angle / 360`` (mm) for a thread pitch in mm."""
    try:
        pitch = float(pitch_mm)
    except (TypeError, ValueError):
        pitch = math.nan
    if not (math.isfinite(pitch) and pitch > 0):
        raise ValueError(f"pitch_mm must be a finite number > 0 mm, got {pitch_mm!r}")
    return pitch * np.asarray(angle_deg, dtype=np.float64) / 360.0


def _as_features(X: npt.ArrayLike, name: str = "X", n_features: int | None = None) -> tuple[FloatArray, bool]:
    """(N, p) float64 finite array and whether the input was one (p,) sample."""
    arr = np.asarray(X, dtype=np.float64)
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (N, p) or (p,), got {arr.shape}")
    if n_features is not None and arr.shape[1] != n_features:
        raise ValueError(f"{name} has {arr.shape[1]} features but the model was trained on {n_features}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr, single


MIN_VALIDATION_GROUPS = 5
"""With fewer groups (fasteners) than this, the early-stopping validation part is a share of
*every* group's samples instead of whole groups: holding one of 2-4 fasteners out would train the
net on the others alone (with 2 fasteners on one) and stop it after a few iterations."""


def _split(
    n: int, groups: FloatArray | None, fraction: float, rng: np.random.Generator
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Train / validation indices. By whole groups when given (validation groups are unseen) and
    there are at least ``MIN_VALIDATION_GROUPS`` of them; with fewer, ``fraction`` of each group's
    samples (every group trains and validates)."""
    all_idx = np.arange(n)
    if fraction <= 0:
        return all_idx, all_idx[:0]
    target = max(1, int(round(fraction * n)))
    if groups is not None:
        uniq, inverse = np.unique(groups, return_inverse=True)
        if 2 <= len(uniq) < MIN_VALIDATION_GROUPS:
            val: list[int] = []
            for g in range(len(uniq)):
                members = all_idx[inverse == g]
                k = int(round(fraction * len(members)))
                if len(members) >= 2 and k >= 1:
                    val.extend(rng.choice(members, size=min(k, len(members) - 1), replace=False).tolist())
            val_mask = np.zeros(n, bool)
            val_mask[val] = True
            return all_idx[~val_mask], all_idx[val_mask]
        if len(uniq) >= 2:
            counts = np.bincount(inverse)
            chosen: list[int] = []
            total = 0
            for g in rng.permutation(len(uniq)):
                if total >= target or len(chosen) == len(uniq) - 1:
                    break
                chosen.append(int(g))
                total += int(counts[g])
            val_mask = np.isin(inverse, chosen)
            return all_idx[~val_mask], all_idx[val_mask]
        warnings.warn(
            "groups has a single value: the validation part is split by sample, so it is not unseen",
            UserWarning,
            stacklevel=4,
        )
    if n < 2:
        return all_idx, all_idx[:0]
    target = min(target, n - 1)
    perm = rng.permutation(n)
    return np.sort(perm[target:]), np.sort(perm[:target])


@contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    """Run with ``n`` torch intra-op threads (None: unchanged), restoring the previous count."""
    if n is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _training_set_id(X: FloatArray, y: FloatArray, groups: Any, w: FloatArray | None) -> str:
    h = hashlib.sha256()
    h.update(repr(X.shape).encode())
    h.update(np.ascontiguousarray(X).tobytes())
    h.update(np.ascontiguousarray(y).tobytes())
    if groups is not None:
        h.update(repr(np.asarray(groups).tolist()).encode())
    if w is not None:
        h.update(np.ascontiguousarray(w).tobytes())
    return h.hexdigest()[:16]


class _Estimator:
    """``get_params`` / ``set_params`` from the ``__init__`` signature, and the derived outputs."""

    metrics_: dict[str, Any]
    """Fit metrics (training and validation RMSE, fit time, ...), or a model file's."""
    training_set_id_: str | None
    """Hash of the training arrays (None when a model file does not record it)."""
    metadata_: dict[str, Any]
    """The JSON sidecar of the model file it was loaded from (``load_model``)."""

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Hyperparameters as passed to ``__init__``."""
        names = [p for p in inspect.signature(type(self).__init__).parameters if p != "self"]
        out = {name: getattr(self, name) for name in names}
        if deep:
            for name, value in list(out.items()):
                if isinstance(value, _Estimator):
                    out.update({f"{name}__{k}": v for k, v in value.get_params().items()})
        return out

    def set_params(self, **params: Any) -> _Estimator:
        """Set hyperparameters (``estimator__x`` reaches a nested estimator); returns self."""
        valid = self.get_params(deep=False)
        for key, value in params.items():
            head, _, rest = key.partition("__")
            if head not in valid:
                raise ValueError(f"invalid parameter {head!r} for {type(self).__name__}; valid: {', '.join(valid)}")
            if rest:
                getattr(self, head).set_params(**{rest: value})
            else:
                setattr(self, head, value)
        return self

    def __repr__(self) -> str:
        sig = inspect.signature(type(self).__init__).parameters
        args = [
            f"{k}={v!r}"
            for k, v in self.get_params(deep=False).items()
            if sig[k].default is inspect.Parameter.empty or v != sig[k].default
        ]
        return f"{type(self).__name__}({', '.join(args)})"

    def _reset(self) -> None:
        for key in [k for k in vars(self) if k.endswith("_") and not k.startswith("__")]:
            delattr(self, key)
        self._folded: FoldedNet | None = None

    def _check_fitted(self) -> FoldedNet:
        folded = getattr(self, "_folded", None)
        if folded is None:
            raise NotFittedError(f"this {type(self).__name__} is not fitted: call fit() or load() first")
        return folded

    def predict(self, X: npt.ArrayLike) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def predict_state(self, X: npt.ArrayLike) -> Any:
        """Continuous tightness state ``1 + angle / 45`` (not clipped to 1..7); shape as ``predict``."""
        out = angle_to_state(self.predict(X))
        return float(out) if out.ndim == 0 else out

    def predict_travel_mm(self, X: npt.ArrayLike, pitch_mm: float) -> Any:
        """Bolt travel ``pitch_mm * angle / 360`` (mm); shape as ``predict``."""
        out = angle_to_travel_mm(self.predict(X), pitch_mm)
        return float(out) if out.ndim == 0 else out

    def save(self, path: str | Path, *, config: Any = None, metadata: dict[str, Any] | None = None) -> Path:
        """Write ``path`` (weights, ``.pt``) and ``path.with_suffix('.json')`` (metadata), atomically.

        Args:
            path: weights file, must end in ``.pt``; the JSON sidecar goes beside it.
            config: the ``PipelineConfig`` (or its dict) the features came from; its hash is stored
                and checked by ``load(..., expected_config_hash=...)``.
            metadata: extra JSON-able fields; ``training_set_id`` and ``metrics`` keys override or
                extend the fitted ones, the rest is stored under ``"metadata"``.

        Returns:
            The weights path.
        """
        from cpd_viewer.model.ensemble import EnsembleRegressor
        from cpd_viewer.model.persist import save_model
        from cpd_viewer.model.regressor import AngleRegressor

        if not isinstance(self, AngleRegressor | EnsembleRegressor):
            raise TypeError(f"{type(self).__name__} has no model file format")
        return save_model(self, Path(path), config=config, metadata=metadata)


__all__ = ["DEFAULT_MAX_ITER", "DEFAULT_PATIENCE", "DEG_PER_STATE", "TRAINERS", "angle_to_state", "angle_to_travel_mm"]
