"""Each fastener's reference scan: a scan of that fastener whose state is known (its fully loose
scan at installation, or any labelled scan), against which the reference-relative feature sets
measure the change (``featuresets``: rel-top, rel-gap).

Kept in the ``settings`` table (key ``reference:<fastener id>``, JSON value): no schema change,
one row per fastener, replaced when the reference is changed (the label history stays the
append-only record of what each scan is).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from cpd_viewer.errors import StoreError

from ._base import StoreBase
from ._sqlite import utc_now

REFERENCE_PREFIX = "reference:"


@dataclass(frozen=True)
class Reference:
    """A fastener's reference scan."""

    fastener_id: str
    scan_id: int
    angle_deg: float
    """The reference's bolt angle (its state): the relative estimate is this + the change."""
    annotator: str
    set_at: str


class ReferencesMixin(StoreBase):
    """``LabelStore``'s fastener references."""

    def set_reference(self, scan_id: int, angle_deg: float, *, annotator: str) -> Reference:
        """Make ``scan_id`` its fastener's reference at ``angle_deg`` (replaces an earlier one).

        Raises:
            StoreError: No such scan, or the scan has no fastener id (references are per fastener).
        """
        if not 0.0 <= float(angle_deg) <= 360.0:
            raise StoreError(f"{self.path}: reference angle must be in 0..360 degrees, got {angle_deg}")
        with self._db.transaction() as db:
            row = db.execute("SELECT fastener_id FROM scans WHERE id = ?", (int(scan_id),)).fetchone()
            if row is None:
                raise StoreError(f"{self.path}: no scan {scan_id}")
            if not row[0]:
                raise StoreError(f"{self.path}: scan {scan_id} has no fastener id; a reference belongs to a fastener")
            ref = Reference(str(row[0]), int(scan_id), float(angle_deg), str(annotator), utc_now())
            self._set_setting(
                db,
                REFERENCE_PREFIX + ref.fastener_id,
                json.dumps(
                    {
                        "scan_id": ref.scan_id,
                        "angle_deg": ref.angle_deg,
                        "annotator": ref.annotator,
                        "set_at": ref.set_at,
                    }
                ),
            )
        return ref

    def clear_reference(self, fastener_id: str) -> None:
        """The fastener has no reference any more."""
        with self._db.transaction() as db:
            self._set_setting(db, REFERENCE_PREFIX + str(fastener_id), None)

    def references(self) -> dict[str, Reference]:
        """Fastener id -> its reference."""
        with self._db.read() as db:
            rows = db.execute("SELECT key, value FROM settings WHERE key LIKE ?", (REFERENCE_PREFIX + "%",)).fetchall()
        out: dict[str, Reference] = {}
        for key, value in rows:
            d: dict[str, Any] = json.loads(value)
            f = key[len(REFERENCE_PREFIX) :]
            out[f] = Reference(
                f, int(d["scan_id"]), float(d["angle_deg"]), str(d.get("annotator", "")), str(d.get("set_at", ""))
            )
        return out

    def get_reference(self, fastener_id: str) -> Reference | None:
        """The fastener's reference, or None."""
        return self.references().get(str(fastener_id))


__all__ = ["REFERENCE_PREFIX", "Reference", "ReferencesMixin"]
