"""One training-settings class for the app's Retrain and for every evaluation fit, and the one
factory that turns it into a net (``build_net``). No torch at import: the workspace and the
evaluation read settings without loading the model code.

The app (``workspace.json`` ``training``; ``TrainingSettings()``) trains an ensemble of
``n_members`` nets with ``n_hidden`` units (None: the feature set's default,
``cpd_viewer.featuresets``) and cross-validates with ``cv_members`` nets per fold over
``cv_folds`` fastener-grouped folds. The evaluation (``TrainingSettings.evaluation()``: the
paper's single net of 10 units) fits one regressor per split; scalar features try
``scalar_candidates`` by an inner grouped CV of ``inner_folds`` folds.

Older names are still read: ``hidden`` / ``members`` (the evaluation's former
``RegressionSettings``) map to ``n_hidden`` / ``n_members``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cpd_viewer.model.ensemble import EnsembleRegressor
    from cpd_viewer.model.regressor import AngleRegressor

TRAINERS = ("lm", "lbfgs", "adam")
"""``AngleRegressor`` trainers: Levenberg-Marquardt (the paper's), L-BFGS, Adam."""
SCALAR_CANDIDATES = ("net", "linear", "isotonic")
"""Regressors an evaluation may try for scalar features."""
PAPER_HIDDEN = 10
"""The paper's hidden units (n = 10): the default when no feature set says otherwise."""
OLD_NAMES = {"hidden": "n_hidden", "members": "n_members"}
"""Field names of earlier files -> the current ones."""


@dataclass(frozen=True)
class TrainingSettings:
    """How a regressor is trained (``workspace.json`` ``training``; the evaluation's ``regression``)."""

    trainer: str = "lm"
    """'lm' (Levenberg-Marquardt, the paper's), 'lbfgs' or 'adam'."""
    n_hidden: int | None = None
    """Hidden sigmoid units; None: the feature set's default (``featuresets.hidden_units``: the
    paper's 10 for 'cpd', 3 for the one-number 'gap-plus')."""
    n_members: int = 5
    """Nets per model: the app's registered ensemble (their spread is the suggestion's
    uncertainty); the evaluation fits one (> 1: an ``EnsembleRegressor`` of that many seeds)."""
    max_iter: int | None = None
    """Epoch limit; None: the trainer's default (``regressor.DEFAULT_MAX_ITER``)."""
    seed: int = 0
    """Seeds the app's nets and folds (the evaluation seeds from its protocol instead)."""
    cv_members: int = 1
    """App: nets per cross-validation fold (1 keeps CV cheap; the CV RMSE is of a single net)."""
    cv_folds: int = 5
    """App: fastener-grouped folds (at most the number of fasteners)."""
    scalar_candidates: tuple[str, ...] = SCALAR_CANDIDATES
    """Evaluation: regressors tried for low-dimensional (scalar) features; the one with the lowest
    RMSE on an inner fastener-grouped cross-validation *of the training set* is used."""
    inner_folds: int = 3
    """Evaluation: folds of that inner cross-validation (whole training fasteners)."""

    def __post_init__(self) -> None:
        if self.trainer not in TRAINERS:
            raise ValueError(f"trainer must be lm, lbfgs or adam, got {self.trainer!r}")
        if self.n_hidden is not None and not (isinstance(self.n_hidden, int) and self.n_hidden >= 1):
            raise ValueError(f"n_hidden must be >= 1 (or None for the feature set's default), got {self.n_hidden}")
        if self.n_members < 1 or self.cv_members < 1:
            raise ValueError(f"n_members and cv_members must be >= 1, got {self.n_members}, {self.cv_members}")
        if self.max_iter is not None and self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1 (or None for the trainer's default), got {self.max_iter}")
        if self.cv_folds < 2:
            raise ValueError(f"cv_folds must be >= 2, got {self.cv_folds}")
        candidates = tuple(self.scalar_candidates)
        if not candidates or set(candidates) - set(SCALAR_CANDIDATES):
            raise ValueError(f"scalar candidates must be among net, linear, isotonic, got {self.scalar_candidates}")
        object.__setattr__(self, "scalar_candidates", candidates)
        if self.inner_folds < 2:
            raise ValueError(f"inner_folds must be >= 2, got {self.inner_folds}")

    @classmethod
    def evaluation(cls, **overrides: Any) -> TrainingSettings:
        """The evaluation's defaults: the paper's net (10 units), one per fit; ``overrides`` on top."""
        return cls.from_json({"n_hidden": PAPER_HIDDEN, "n_members": 1, **overrides})

    def hidden_units(self, feature_set: str | None = None) -> int:
        """The net's hidden units: ``n_hidden``, else the feature set's default (10 without one)."""
        if self.n_hidden is not None:
            return int(self.n_hidden)
        if feature_set is None:
            return PAPER_HIDDEN
        from cpd_viewer.featuresets import hidden_units

        return hidden_units(feature_set)

    def to_json(self) -> dict[str, Any]:
        """Every field (what ``workspace.json`` stores)."""
        d = asdict(self)
        d["scalar_candidates"] = list(self.scalar_candidates)
        return d

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> TrainingSettings:
        """From ``to_json`` output or an older file (``hidden`` / ``members`` read as ``n_hidden`` /
        ``n_members``); missing fields take their defaults.

        Raises:
            ValueError: Unknown fields, a field given under both names, or a bad value.
        """
        d: dict[str, Any] = {}
        for key, value in dict(data or {}).items():
            name = OLD_NAMES.get(key, key)
            if name in d:
                raise ValueError(f"training setting {name!r} given twice ({key!r} is its old name)")
            d[name] = value
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown training setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        if "scalar_candidates" in d:
            d["scalar_candidates"] = tuple(d["scalar_candidates"])
        return cls(**d)

    def replace(self, **changes: Any) -> TrainingSettings:
        """A copy with ``changes`` (old names accepted)."""
        return replace(self, **{OLD_NAMES.get(k, k): v for k, v in changes.items()})

    def regression_json(self) -> dict[str, Any]:
        """The evaluation JSON's ``regression`` block: the keys it always had (``trainer``,
        ``hidden``, ``members``, ``scalar_candidates``, ``inner_folds``) plus ``max_iter``."""
        return {
            "trainer": self.trainer,
            "hidden": self.hidden_units(),
            "members": self.n_members,
            "scalar_candidates": list(self.scalar_candidates),
            "inner_folds": self.inner_folds,
            "max_iter": self.max_iter,
        }

    # The evaluation's former RegressionSettings fields, read-only.
    @property
    def hidden(self) -> int:
        """Old name of ``hidden_units()`` (the evaluation's ``RegressionSettings.hidden``)."""
        return self.hidden_units()

    @property
    def members(self) -> int:
        """Old name of ``n_members``."""
        return self.n_members


def build_net(
    settings: TrainingSettings,
    *,
    seed: int,
    n_hidden: int | None = None,
    n_members: int | None = None,
    ensemble: bool = False,
) -> AngleRegressor | EnsembleRegressor:
    """The one factory of nets: an ``AngleRegressor``, or an ``EnsembleRegressor`` of them.

    Args:
        settings: Trainer, hidden units, epochs, members.
        seed: Seeds the net (an ensemble derives its members' seeds from it).
        n_hidden: Hidden units (default ``settings.hidden_units()``; pass the feature set's).
        n_members: Nets (default ``settings.n_members``).
        ensemble: An ``EnsembleRegressor`` even for one member (``predict_with_uncertainty``).

    Returns:
        An unfitted estimator (scikit-learn API: ``fit(X, y, groups=...)``, ``predict``).
    """
    from cpd_viewer.model.ensemble import EnsembleRegressor
    from cpd_viewer.model.regressor import AngleRegressor

    net = AngleRegressor(
        n_hidden=n_hidden or settings.hidden_units(),
        trainer=settings.trainer,  # type: ignore[arg-type]
        max_iter=settings.max_iter,
        seed=seed,
    )
    members = settings.n_members if n_members is None else int(n_members)
    if members > 1 or ensemble:
        return EnsembleRegressor(net, n_members=members, seed=seed)
    return net


__all__ = ["OLD_NAMES", "PAPER_HIDDEN", "SCALAR_CANDIDATES", "TRAINERS", "TrainingSettings", "build_net"]
