"""Per fastener of an inspection: its estimate, the change since the last inspection, alerts.

The state shown is the reference-relative estimate where the fastener has one (its reference
scan and a relative model: ``line.models``), else the absolute estimate. The change is measured
between the two inspections' estimates of the same fastener (same identity: position or id):
from the relative estimates when both inspections have one, else from the absolute ones.

Alerts (``Thresholds``):

- ``loosened``: the state dropped by more than one state since the last inspection;
- ``turned-back``: the state dropped by one state (the bolt turned back);
- ``failed``: the scan has no estimate (the stage that failed is named);
- ``uncertain``: the ensemble spread is larger than ``uncertain_std_deg``;
- ``flagged``: the features carry warnings (plausibility checks).

A fastener is **loose** when its estimated state is below ``tight_state``; the maintenance list
(``cpd-viewer report``) is every fastener to re-tighten (loose or loosened), to inspect by hand
(failed), or to re-scan (uncertain), by position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from .batch import state_of

if TYPE_CHECKING:
    from cpd_viewer.store import InspectionRow, LabelStore, ScanEstimate


@dataclass(frozen=True)
class Thresholds:
    """What counts as loose, uncertain, changed."""

    tight_state: int = 7
    """States below this are loose (7: anything short of fully tight, 270 degrees)."""
    uncertain_std_deg: float = 22.5
    """Ensemble spread above this (degrees; half a state) is uncertain."""
    loosened_states: int = 1
    """A drop of more than this many states is the 'loosened' alert (a drop of 1..this is 'turned-back')."""

    def __post_init__(self) -> None:
        if not 1 <= self.tight_state <= 7:
            raise ValueError(f"tight_state must be 1..7, got {self.tight_state}")
        if not (self.uncertain_std_deg > 0 and math.isfinite(self.uncertain_std_deg)):
            raise ValueError(f"uncertain_std_deg must be > 0, got {self.uncertain_std_deg}")
        if self.loosened_states < 1:
            raise ValueError(f"loosened_states must be >= 1, got {self.loosened_states}")


@dataclass(frozen=True)
class FastenerStatus:
    """One fastener in one inspection, compared with the previous one."""

    row: InspectionRow
    state: int | None
    """Estimated state 1-7 (None: no estimate)."""
    previous_state: int | None = None
    previous_angle_deg: float | None = None
    previous_inspection: str | None = None
    change_states: int | None = None
    """state - previous_state (negative: looser)."""
    change_deg: float | None = None
    """Absolute estimate minus the previous one (degrees)."""
    alerts: tuple[str, ...] = ()
    loose: bool = False
    uncertain: bool = False
    failed: bool = False
    flagged: bool = False
    history: tuple[tuple[str, int | None], ...] = field(default=(), compare=False)
    """(inspection id, state) through every inspection up to this one."""

    @property
    def changed(self) -> bool:
        """The state differs from the previous inspection's."""
        return self.change_states not in (None, 0)

    @property
    def action(self) -> str | None:
        """What the maintenance list says: 're-tighten', 'inspect' (failed), 're-scan' (uncertain), or None."""
        if self.failed:
            return "inspect"
        if self.loose or "loosened" in self.alerts or "turned-back" in self.alerts:
            return "re-tighten"
        if self.uncertain:
            return "re-scan"
        return None


def shown_angle(e: ScanEstimate) -> float:
    """The estimate a person sees: the reference-relative one when there is one, else the absolute."""
    return float(e.relative_angle_deg if e.relative_angle_deg is not None else e.angle_deg)  # type: ignore[arg-type]


def fastener_statuses(
    store: LabelStore,
    inspection_id: str,
    thresholds: Thresholds | None = None,
) -> list[FastenerStatus]:
    """Every fastener of an inspection in line order, with change and alerts (module docstring).

    Raises:
        StoreError: No such inspection.
    """
    th = thresholds or Thresholds()
    rows = store.inspection_rows(inspection_id)
    prev = store.previous_inspection(inspection_id)
    before = {r.fastener.id: r for r in store.inspection_rows(prev.id)} if prev is not None else {}
    history = _histories(store, inspection_id)
    return [
        status_of(r, before.get(r.fastener.id), th, prev.id if prev else None, history.get(r.fastener.id, ()))
        for r in rows
    ]


def _histories(store: LabelStore, upto: str) -> dict[int, tuple[tuple[str, int | None], ...]]:
    ins = [i.id for i in store.list_inspections()]
    ins = ins[: ins.index(upto) + 1]
    out: dict[int, list[tuple[str, int | None]]] = {}
    for iid in ins:
        for r in store.inspection_rows(iid):
            e = r.estimate
            out.setdefault(r.fastener.id, []).append(
                (iid, state_of(shown_angle(e)) if e is not None and e.ok else None)
            )
    return {k: tuple(v) for k, v in out.items()}


def status_of(
    row: InspectionRow,
    previous: InspectionRow | None,
    th: Thresholds,
    previous_inspection: str | None = None,
    history: tuple[tuple[str, int | None], ...] = (),
) -> FastenerStatus:
    """One fastener's status from its row and the previous inspection's row (None: first seen)."""
    e = row.estimate
    alerts: list[str] = []
    if e is None or not e.ok or e.angle_deg is None:
        failed = e is not None and not e.ok
        if failed:
            alerts.append("failed")
        return FastenerStatus(
            row,
            None,
            previous_inspection=previous_inspection,
            alerts=tuple(alerts),
            failed=failed,
            flagged=bool(e is not None and e.flags),
            history=history,
        )
    state = state_of(shown_angle(e))
    pe = previous.estimate if previous is not None else None
    p_state = p_angle = change = change_deg = None
    if pe is not None and pe.ok and pe.angle_deg is not None:
        both_rel = e.relative_angle_deg is not None and pe.relative_angle_deg is not None
        now = float(e.relative_angle_deg if both_rel else e.angle_deg)  # type: ignore[arg-type]
        p_angle = float(pe.relative_angle_deg if both_rel else pe.angle_deg)  # type: ignore[arg-type]
        p_state = state_of(p_angle)
        change = state_of(now) - p_state
        change_deg = now - p_angle
        if -change > th.loosened_states:
            alerts.append("loosened")
        elif change < 0:
            alerts.append("turned-back")
    std = e.relative_std_deg if e.relative_angle_deg is not None else e.std_deg
    uncertain = std is not None and float(std) > th.uncertain_std_deg
    if uncertain:
        alerts.append("uncertain")
    flagged = bool(e.flags)
    if flagged:
        alerts.append("flagged")
    return FastenerStatus(
        row,
        state,
        p_state,
        p_angle,
        previous_inspection,
        change,
        change_deg,
        tuple(alerts),
        loose=state < th.tight_state,
        uncertain=uncertain,
        failed=False,
        flagged=flagged,
        history=history,
    )


__all__ = ["FastenerStatus", "Thresholds", "fastener_statuses", "shown_angle", "status_of"]
