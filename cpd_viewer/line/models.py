"""The models a batch predicts with: the absolute estimate and the reference-relative one.

The workspace's active model serves its feature set (``Workspace.model_features``); its
partner under the same pipeline config, when one is registered, gives the other estimate:

- active model absolute (e.g. ``gap-plus``): the absolute estimate; the newest model of a
  reference-relative set on that base (``rel-gap``) gives the relative one;
- active model relative (``rel-gap``): the relative estimate; the newest model of its base set
  (``gap-plus``) gives the absolute one.

Both read the same cached base vector (``featuresets.base_feature_set``). A relative estimate
is the fastener's reference angle plus the predicted change since its reference scan
(``workspace.relative``); a scan whose fastener has no reference (or whose reference has no
features yet) has none. When the workspace has only a relative model, a scan without a usable
reference has no estimate at all (stage ``reference``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from cpd_viewer.errors import CpdError, ModelError

if TYPE_CHECKING:
    from cpd_viewer.store import Reference
    from cpd_viewer.workspace import Workspace


@dataclass
class BatchModels:
    """The batch's models (see the module docstring)."""

    version: int
    """The active model's version: the key of the batch's estimates."""
    feature_set: str
    absolute: tuple[int, Any] | None = None
    """(version, model) of the absolute estimate."""
    relative: tuple[int, Any, str] | None = None
    """(version, model, feature set) of the relative estimate."""
    refs: dict[str, tuple[Reference, np.ndarray]] = field(default_factory=dict)
    """Fastener id -> (its reference, the reference scan's cached base vector)."""
    indexes: dict[str, Any] = field(default_factory=dict)
    """'absolute' / 'relative' -> the model's training set (``evaluation.ambiguity.NeighbourIndex``,
    ``workspace.neighbours``), where the model has one."""
    model_flags: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """'absolute' / 'relative' -> what the model's own cross-validation says about every one of
    its estimates (``workspace.modelling.model_flags``: an unbounded model)."""

    def describe(self) -> str:
        """``model v3 (gap-plus); relative: v4 (rel-gap)``."""
        parts = []
        if self.absolute is not None:
            parts.append(f"absolute v{self.absolute[0]}")
        if self.relative is not None:
            parts.append(f"relative v{self.relative[0]} ({self.relative[2]})")
        return f"model v{self.version} ({self.feature_set}): " + ", ".join(parts)

    @property
    def n_features(self) -> int:
        """Inputs the models take."""
        if self.absolute is not None:
            return int(self.absolute[1].n_features_in_)
        if self.relative is not None:
            return int(self.relative[1].n_features_in_)
        raise ModelError(f"batch models of v{self.version} hold no model")

    def predict(
        self, X: np.ndarray, fastener_ids: list[str | None]
    ) -> tuple[list[tuple[float, float] | None], list[tuple[float, float, int] | None]]:
        """Per row of ``X`` (cached base vectors): the absolute (angle, std) and the relative
        (angle, std, reference scan id) estimates, None where there is none."""
        n = len(X)
        absolute: list[tuple[float, float] | None] = [None] * n
        relative: list[tuple[float, float, int] | None] = [None] * n
        if n == 0:
            return absolute, relative
        if self.absolute is not None:
            mean, std = self.absolute[1].predict_with_uncertainty(X)
            absolute = [(float(a), float(s)) for a, s in zip(np.atleast_1d(mean), np.atleast_1d(std), strict=True)]
        if self.relative is not None:
            rows, Xr = self._changes(X, fastener_ids)
            if rows:
                mean, std = self.relative[1].predict_with_uncertainty(Xr)
                for i, a, s in zip(rows, np.atleast_1d(mean), np.atleast_1d(std), strict=True):
                    ref = self.refs[fastener_ids[i]][0]  # type: ignore[index]
                    relative[i] = (float(ref.angle_deg + a), float(s), int(ref.scan_id))
        return absolute, relative

    def _changes(self, X: np.ndarray, fastener_ids: list[str | None]) -> tuple[list[int], np.ndarray]:
        """The rows whose fastener has a reference, and their change since it (the relative input)."""
        rows = [i for i, f in enumerate(fastener_ids) if f is not None and f in self.refs]
        if not rows:
            return rows, np.zeros((0, X.shape[1] if X.ndim == 2 else 0))
        return rows, np.stack([X[i] - self.refs[fastener_ids[i]][1] for i in rows])  # type: ignore[index]

    def flags(self, X: np.ndarray, fastener_ids: list[str | None]) -> list[tuple[str, ...]]:
        """Per row of ``X``: what the models' training sets say about it (ambiguous / novel,
        ``evaluation.ambiguity.flag_messages``); empty tuples where the models have none."""
        from cpd_viewer.evaluation.ambiguity import flag_messages

        out: list[tuple[str, ...]] = [() for _ in range(len(X))]
        idx = self.indexes.get("absolute")
        if idx is not None and len(X) and idx.n_features == X.shape[1]:
            chk = idx.check(X)
            out = [flag_messages(chk, i) for i in range(len(X))]
        if self.absolute is not None:
            out = [f + self.model_flags.get("absolute", ()) for f in out]
        idx = self.indexes.get("relative")
        rows, Xr = self._changes(X, fastener_ids)
        if idx is not None and rows and idx.n_features == X.shape[1]:
            chk = idx.check(Xr)
            for j, i in enumerate(rows):
                out[i] = tuple(dict.fromkeys(out[i] + tuple(f"relative {m}" for m in flag_messages(chk, j))))
        for i in rows if self.relative is not None else ():
            out[i] = out[i] + tuple(f"relative {m}" for m in self.model_flags.get("relative", ()))
        return out


def batch_models(ws: Workspace) -> BatchModels:
    """The active model and its partner (module docstring).

    Raises:
        CpdError: No model serves the workspace's feature set and config (one line, what to do).
        ModelError: A model's files are missing or corrupt.
    """
    from cpd_viewer.featuresets import base_feature_set, is_relative
    from cpd_viewer.workspace.modelling import model_flags
    from cpd_viewer.workspace.models import model_feature_set, model_path, read_model
    from cpd_viewer.workspace.neighbours import index_for

    rec = ws.active_model()
    if rec is None:
        raise CpdError(
            f"{ws.root}: no model for feature set {ws.model_features!r} under config {ws.config_hash}: "
            "label and retrain first (cpd-viewer serve), then run the batch"
        )
    model = ws.load_model(rec.version)
    if model is None:
        raise ModelError(f"{ws.root}: model v{rec.version} has no file")
    fs, h = ws.model_features, ws.config_hash
    out = BatchModels(rec.version, fs)
    weights = model_path(ws.root, rec)
    own = None if weights is None else index_for(weights)
    if own is not None:
        out.indexes["relative" if is_relative(fs) else "absolute"] = own
    out.model_flags["relative" if is_relative(fs) else "absolute"] = model_flags(rec)
    if is_relative(fs):
        out.relative = (rec.version, model, fs)

        def want(name: str) -> bool:  # the absolute partner of a relative model
            return name == base_feature_set(fs)
    else:
        out.absolute = (rec.version, model)

        def want(name: str) -> bool:  # the relative partner of an absolute model
            return is_relative(name) and base_feature_set(name) == fs

    for r in reversed(ws.store.list_models()):  # the newest partner whose files are whole
        name = model_feature_set(r)
        if r.config_hash != h or not want(name) or r.path is None:
            continue
        try:
            m = read_model(ws.root, r, feature_set=name, config_hash=h)
        except ModelError:
            continue
        if m is None or m.n_features_in_ != model.n_features_in_:
            continue
        if is_relative(name):
            out.relative = (r.version, m, name)
        else:
            out.absolute = (r.version, m)
        out.model_flags["relative" if is_relative(name) else "absolute"] = model_flags(r)
        partner = model_path(ws.root, r)
        pidx = None if partner is None else index_for(partner)
        if pidx is not None:
            out.indexes["relative" if is_relative(name) else "absolute"] = pidx
        break
    if out.relative is not None:
        from cpd_viewer.workspace.relative import reference_vectors

        out.refs = reference_vectors(ws.store, ws.cache, ws.feature_key)
    return out


__all__ = ["BatchModels", "batch_models"]
