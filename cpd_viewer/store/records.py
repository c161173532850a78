"""Frozen records the store returns, and ``ScanFilter``, the scan browser's query."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from .schema import ANGLES_DEG, DIRECTIONS, FLAGS

Direction = Literal["tighten", "loosen"]
FlagName = Literal["unsure", "bad_scan"]
Order = Literal["id", "uncertain", "disagreement"]


@dataclass(frozen=True)
class Scan:
    """One scan file, identified by its content."""

    id: int
    path: str
    """As given to ``add_scan``; relative paths are relative to the workspace (``LabelStore.resolve``)."""
    sha256: str
    """64 hex digits of the file content (``sha256_file``)."""
    fastener_id: str | None
    """The physical fastener (the group of fastener-grouped splits)."""
    fastener_type: str | None
    units: str | None
    """Units of the file as imported ("m", "mm"); None when inferred at load time."""
    n_points: int | None
    added_at: str
    """UTC ISO 8601."""
    source: str | None
    """The import batch (e.g. ``"import 2026-05-09 manifest.csv"``)."""
    meta: dict[str, Any] = field(default_factory=dict, compare=False)
    """Free JSON: synthetic truth (``true_angle_deg``, ``true_direction``, ...), scanner settings."""


@dataclass(frozen=True)
class LabelEvent:
    """One row of the append-only label history."""

    id: int
    scan_id: int
    kind: Literal["label", "retract"]
    """``'retract'`` is an undo: it cancels the label event ``retracts``."""
    angle_deg: int
    """One of 0, 45, ..., 270 (a retract copies the retracted label's)."""
    direction: Direction
    annotator: str
    created_at: str
    """UTC ISO 8601."""
    config_hash: str
    """Pipeline config the annotator was looking at."""
    model_version: int | None
    """Model whose suggestion was available (shown, or hidden when ``blind``)."""
    suggestion_deg: float | None
    suggestion_std_deg: float | None
    blind: bool
    """True when the suggestion was hidden until the label was in."""
    note: str | None
    retracts: int | None

    @property
    def state(self) -> int:
        """State 1..7 (0 degrees is state 1, 270 degrees state 7)."""
        return ANGLES_DEG.index(self.angle_deg) + 1


@dataclass(frozen=True)
class FlagEvent:
    """One row of the append-only flag history."""

    id: int
    scan_id: int
    flag: Literal["unsure", "bad_scan", "clear"]
    clears: FlagName | None
    """For ``'clear'``: the one flag lowered, or None for all of them."""
    reason: str | None
    annotator: str
    created_at: str


@dataclass(frozen=True)
class ModelRecord:
    """One registered model."""

    version: int
    """Monotonic integer, never reused."""
    created_at: str
    config_hash: str
    trainer: str
    n_labels: int
    metrics: dict[str, Any] = field(compare=False)
    path: str | None
    training_set_id: str | None
    note: str | None


@dataclass(frozen=True)
class Prediction:
    """A model's estimate for one scan."""

    scan_id: int
    model_version: int
    angle_deg: float
    std_deg: float | None
    """Uncertainty (e.g. ensemble spread), degrees."""
    created_at: str


@dataclass(frozen=True)
class StageStatus:
    """Whether the pipeline ran on a scan under one config."""

    scan_id: int
    config_hash: str
    ok: bool
    failed_stage: str | None
    message: str | None
    updated_at: str


@dataclass(frozen=True)
class ScanRow:
    """One line of the scan browser."""

    scan: Scan
    label: LabelEvent | None
    """The current label, or None."""
    flags: tuple[str, ...]
    """Current flags, sorted."""
    prediction: Prediction | None
    """For the filter's model version (the active model by default)."""
    failed_stage: str | None
    """A stage that failed (for the filter's config hash, else under any config)."""
    failure_message: str | None


@dataclass(frozen=True)
class Counts:
    """Progress numbers for the browser."""

    total: int
    labelled: int
    unlabelled: int
    per_state: dict[int, int]
    """Current labels per angle (every angle of ``ANGLES_DEG`` present)."""
    per_direction: dict[str, int]
    per_state_direction: dict[tuple[int, str], int]
    flagged: int
    """Scans with at least one current flag."""
    per_flag: dict[str, int]
    stage_failed: int | None
    """Scans with a failed stage under ``counts(config_hash=...)``; None without it."""


@dataclass(frozen=True)
class TrainingRow:
    """One current label usable for training."""

    scan_id: int
    sha256: str
    path: str
    fastener_id: str | None
    angle_deg: int
    direction: Direction


@dataclass(frozen=True)
class ScanFilter:
    """Which scans the browser lists, and in which order. Conditions combine with AND.

    ``list_scans("name")`` takes a preset (``ScanFilter.preset``): ``all``, ``unlabelled``,
    ``labelled``, ``flagged``, ``disagree``, ``uncertain``, ``stage_failed``, ``queue``.
    """

    labelled: bool | None = None
    """True: only scans with a current label; False: only unlabelled ones."""
    state_deg: int | None = None
    """Only scans whose current label is this angle."""
    predicted_state_deg: int | None = None
    """Only scans whose prediction (by ``model_version``) is nearest this state, the estimate
    clipped to the 0-270 degree scale first (as ``nearest_state_deg``; ties go to the lower state)."""
    direction: Direction | None = None
    """Only scans whose current label has this direction."""
    flagged: bool | None = None
    """True: at least one current flag; False: none."""
    flag: FlagName | None = None
    """Only scans with this current flag."""
    exclude_bad_scans: bool = False
    """Drop scans flagged ``bad_scan``."""
    disagree: bool = False
    """Only labelled scans with ``|prediction - label| > threshold_deg`` for ``model_version``."""
    threshold_deg: float = 22.5
    """Disagreement threshold (degrees); half a state by default."""
    stage_failed: bool = False
    """Only scans whose pipeline failed (under ``config_hash``, or any config when None)."""
    fastener_id: str | None = None
    path_contains: str | None = None
    """Case-insensitive substring of the path (jump to a scan by name)."""
    model_version: int | None = None
    """Model for predictions, ``disagree`` and ``uncertain`` order; None: the active model."""
    config_hash: str | None = None
    order: Order = "id"
    """``id`` (import order); ``uncertain`` (largest prediction std first, scans without a
    prediction last); ``disagreement`` (largest ``|prediction - label|`` first). Ties by id."""

    def __post_init__(self) -> None:
        if self.state_deg is not None and self.state_deg not in ANGLES_DEG:
            raise ValueError(f"state_deg must be one of {ANGLES_DEG}, got {self.state_deg}")
        if self.predicted_state_deg is not None and self.predicted_state_deg not in ANGLES_DEG:
            raise ValueError(f"predicted_state_deg must be one of {ANGLES_DEG}, got {self.predicted_state_deg}")
        if self.direction is not None and self.direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {self.direction!r}")
        if self.flag is not None and self.flag not in FLAGS:
            raise ValueError(f"flag must be one of {FLAGS}, got {self.flag!r}")
        if self.order not in ("id", "uncertain", "disagreement"):
            raise ValueError(f"order must be 'id', 'uncertain' or 'disagreement', got {self.order!r}")
        if not self.threshold_deg >= 0:
            raise ValueError(f"threshold_deg must be >= 0, got {self.threshold_deg}")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ScanFilter:
        """A named filter of the scan browser, with optional field overrides.

        ``queue`` is the "next most useful scan" list: unlabelled, not bad scans, most uncertain first.

        Raises:
            ValueError: Unknown name or field.
        """
        presets: dict[str, dict[str, Any]] = {
            "all": {},
            "unlabelled": {"labelled": False},
            "labelled": {"labelled": True},
            "flagged": {"flagged": True},
            "disagree": {"disagree": True, "order": "disagreement"},
            "uncertain": {"order": "uncertain"},
            "stage_failed": {"stage_failed": True},
            "queue": {"labelled": False, "exclude_bad_scans": True, "order": "uncertain"},
        }
        if name not in presets:
            raise ValueError(f"unknown scan filter {name!r}; choose from {', '.join(presets)}")
        known = {f.name for f in fields(cls)}
        unknown = set(overrides) - known
        if unknown:
            raise ValueError(f"unknown ScanFilter field(s): {', '.join(sorted(unknown))}")
        return replace(cls(**presets[name]), **overrides)
