"""``EnsembleRegressor``: ``n_members`` ``AngleRegressor``s with different seeds; their spread
is the uncertainty of a suggestion."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from cpd_viewer.model.estimator import (
    DEG_PER_STATE,
    _as_features,
    _Estimator,
    _training_set_id,
    angle_to_state,
    angle_to_travel_mm,
)
from cpd_viewer.model.net import FloatArray, FoldedNet, Scaler
from cpd_viewer.model.regressor import AngleRegressor
from cpd_viewer.model.trainers import Callback, TrainInfo


class EnsembleRegressor(_Estimator):
    """``n_members`` ``AngleRegressor``s with different seeds; their spread is the uncertainty.

    Member ``i`` is a clone of ``estimator`` with its own seed (so its own weight init and its own
    validation fasteners). With ``bootstrap=True`` each member also trains on a bootstrap resample
    (of whole groups when ``fit`` gets ``groups``), passed as integer sample weights so duplicates
    never straddle the train / validation split. Seeds alone are the default: deep-ensemble results
    (Lakshminarayanan et al. 2017) found bagging no better for uncertainty and worse for accuracy.

    Args:
        estimator: the member template (hyperparameters only); None = ``AngleRegressor()``.
        n_members: ensemble size (>= 2 for a non-zero std).
        bootstrap: resample the training set per member.
        seed: seeds the member seeds and the bootstrap draws.
    """

    def __init__(
        self, estimator: AngleRegressor | None = None, n_members: int = 5, *, bootstrap: bool = False, seed: int = 0
    ) -> None:
        self.estimator = estimator
        self.n_members = n_members
        self.bootstrap = bootstrap
        self.seed = seed

    def _member_seeds(self) -> list[int]:
        return [
            int(np.random.SeedSequence([int(self.seed), i]).generate_state(1)[0] >> 1) for i in range(self.n_members)
        ]

    def fit(
        self,
        X: npt.ArrayLike,
        y: npt.ArrayLike,
        *,
        groups: npt.ArrayLike | None = None,
        sample_weight: npt.ArrayLike | None = None,
        callback: Callback | None = None,
    ) -> EnsembleRegressor:
        """Train every member from scratch (arguments as ``AngleRegressor.fit``).

        The callback's ``TrainInfo`` carries ``member`` / ``n_members``; ``progress`` spans all members.

        Returns:
            self, with ``members_`` (list of fitted ``AngleRegressor``), ``n_features_in_``,
            ``metrics_`` (per-member metrics and their mean) and ``training_set_id_``.
        """
        self._reset()
        if not (isinstance(self.n_members, (int, np.integer)) and self.n_members >= 1):
            raise ValueError(f"n_members must be an int >= 1, got {self.n_members!r}")
        base = self.estimator if self.estimator is not None else AngleRegressor()
        if not isinstance(base, AngleRegressor):
            raise ValueError(f"estimator must be an AngleRegressor, got {type(base).__name__}")
        Xa, _ = _as_features(X, "X")
        ya = np.asarray(y, dtype=np.float64)
        if ya.shape != (len(Xa),):
            raise ValueError(f"y must have shape ({len(Xa)},), got {ya.shape}")
        ga = None if groups is None else np.asarray(groups)
        if ga is not None and ga.shape != (len(Xa),):
            raise ValueError(f"groups must have shape ({len(Xa)},), got {ga.shape}")
        w0 = np.ones(len(Xa)) if sample_weight is None else np.asarray(sample_weight, dtype=np.float64)
        if w0.shape != (len(Xa),):
            raise ValueError(f"sample_weight must have shape ({len(Xa)},), got {w0.shape}")
        boot_rng = np.random.default_rng(np.random.SeedSequence([int(self.seed), 10**6]))
        members: list[AngleRegressor] = []
        for i, member_seed in enumerate(self._member_seeds()):
            params = base.get_params(deep=False)
            params["seed"] = member_seed
            member = AngleRegressor(**params)
            Xi, yi, gi = Xa, ya, ga
            wi = None if sample_weight is None else w0
            if self.bootstrap:
                if ga is not None:
                    uniq, inverse = np.unique(ga, return_inverse=True)
                    counts = np.bincount(boot_rng.integers(0, len(uniq), len(uniq)), minlength=len(uniq))[inverse]
                else:
                    counts = np.bincount(boot_rng.integers(0, len(Xa), len(Xa)), minlength=len(Xa))
                keep = np.flatnonzero(counts * w0 > 0)
                Xi, yi = Xa[keep], ya[keep]
                gi = None if ga is None else ga[keep]
                wi = (counts * w0)[keep].astype(np.float64)

            member_cb = None
            if callback is not None:

                def member_cb(info: TrainInfo, _i: int = i) -> bool | None:
                    return callback(replace(info, member=_i, n_members=int(self.n_members)))

            member.fit(Xi, yi, groups=gi, sample_weight=wi, callback=member_cb)
            members.append(member)
        self.set_members(members)
        self.training_set_id_ = _training_set_id(Xa, ya, ga, None if sample_weight is None else w0)
        per = [m.metrics_ for m in members]
        self.metrics_ = {
            "members": per,
            "train_rmse_deg": float(np.mean([m["train_rmse_deg"] for m in per])),
            "val_rmse_deg": None
            if any(m["val_rmse_deg"] is None for m in per)
            else float(np.mean([m["val_rmse_deg"] for m in per])),
            "fit_time_s": float(sum(m["fit_time_s"] for m in per)),
        }
        return self

    def set_members(self, members: Sequence[AngleRegressor]) -> EnsembleRegressor:
        """Make this ensemble fitted with already fitted members (e.g. read from a model file).

        Earlier fitted attributes are cleared; ``n_members`` stays the hyperparameter it was.

        Returns:
            self, with ``members_`` and ``n_features_in_``.

        Raises:
            ValueError: No members, a member not fitted, or members with different inputs.
        """
        members = list(members)
        if not members:
            raise ValueError("an ensemble without members")
        for i, m in enumerate(members):
            if not isinstance(m, AngleRegressor) or getattr(m, "_folded", None) is None:
                raise ValueError(f"member {i} is not a fitted AngleRegressor")
        if len({m.n_features_in_ for m in members}) > 1:
            raise ValueError(f"members have different inputs: {sorted({m.n_features_in_ for m in members})}")
        self._reset()
        self.members_ = members
        self.n_features_in_ = members[0].n_features_in_
        self._folded = FoldedNet.build([(m.weights_, Scaler(m.mean_, m.std_), m.y_mean_, m.y_std_) for m in members])
        return self

    def predict_members(self, X: npt.ArrayLike) -> FloatArray:
        """(N, n_members) angles (degrees), one column per member; a (p,) input gives (n_members,)."""
        folded = self._check_fitted()
        Xa, single = _as_features(X, "X", self.n_features_in_)
        out = folded.members_predict(Xa)
        return out[0] if single else out

    def predict(self, X: npt.ArrayLike) -> Any:
        """Ensemble mean angle (degrees): (N,), or a float for a (p,) input."""
        out = np.asarray(self.predict_members(X)).mean(axis=-1)
        return float(out) if out.ndim == 0 else out

    def predict_with_uncertainty(
        self, X: npt.ArrayLike, *, unit: Literal["deg", "state", "mm"] = "deg", pitch_mm: float | None = None
    ) -> tuple[Any, Any]:
        """Ensemble mean and spread (std over members, ddof=1) in degrees, states or bolt travel mm.

        Args:
            X: (N, p) features or one (p,) scan.
            unit: 'deg', 'state' (``1 + angle / 45``; std / 45) or 'mm' (needs ``pitch_mm``).
            pitch_mm: thread pitch (mm) for ``unit='mm'``.

        Returns:
            ``(mean, std)``, each (N,) (floats for a (p,) input). The app labels next the scans
            with the largest std.
        """
        members = np.asarray(self.predict_members(X))
        mean = members.mean(axis=-1)
        std = members.std(axis=-1, ddof=1 if members.shape[-1] > 1 else 0)
        if unit == "state":
            mean, std = angle_to_state(mean), std / DEG_PER_STATE
        elif unit == "mm":
            if pitch_mm is None:
                raise ValueError("unit='mm' needs pitch_mm")
            mean, std = angle_to_travel_mm(mean, pitch_mm), angle_to_travel_mm(std, pitch_mm)
        elif unit != "deg":
            raise ValueError(f"unit must be 'deg', 'state' or 'mm', got {unit!r}")
        if mean.ndim == 0:
            return float(mean), float(std)
        return mean, std

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every member's ``AngleRegressor.state_dict()``, names prefixed ``members.<i>.``.

        Raises:
            NotFittedError: Before ``fit`` / ``load`` / ``set_members``.
        """
        self._check_fitted()
        out: dict[str, torch.Tensor] = {}
        for i, m in enumerate(self.members_):
            out.update({f"members.{i}.{k}": v for k, v in m.state_dict().items()})
        return out

    @staticmethod
    def member_states(state: Mapping[str, torch.Tensor], n_members: int) -> list[dict[str, torch.Tensor]]:
        """Split a ``state_dict()`` back into the members' states.

        Raises:
            ValueError: A tensor name outside ``members.0.`` .. ``members.<n_members - 1>.``.
        """
        parts: list[dict[str, torch.Tensor]] = [{} for _ in range(n_members)]
        for key, value in state.items():
            head, _, rest = key.partition(".")
            idx, _, name = rest.partition(".")
            if head != "members" or not idx.isdigit() or int(idx) >= n_members or not name:
                raise ValueError(f"unexpected tensor {key} in an ensemble of {n_members}")
            parts[int(idx)][name] = value
        return parts

    @classmethod
    def load(cls, path: str | Path, expected_config_hash: str | None = None) -> EnsembleRegressor:
        """Read an ensemble written by ``save``. See ``cpd_viewer.model.load_model``."""
        from cpd_viewer.model.persist import load_model

        return load_model(Path(path), expected_config_hash, expected_kind=cls)  # type: ignore[return-value]


__all__ = ["EnsembleRegressor"]
