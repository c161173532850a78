"""``LabelStore`` part: the append-only label and flag histories (undo is a ``'retract'`` event).

Triggers in the schema refuse UPDATE and DELETE on both tables: a correction is a new label,
an undo a ``'retract'`` event that cancels the latest label, a lowered flag a ``'clear'`` event.
"""

from __future__ import annotations

import sqlite3

from ._base import (
    FLAG_FIELDS,
    LABEL_FIELDS,
    StoreBase,
    check_angle,
    check_direction,
    check_name,
    check_opt_float,
    inserted_id,
    label_of,
)
from ._sqlite import utc_now
from .records import FlagEvent, LabelEvent
from .schema import FLAGS


class EventsMixin(StoreBase):
    """``add_label`` / ``undo_label`` / ``current_label`` / ``label_history`` and the same for flags."""

    # -- labels ------------------------------------------------------------------------------
    def add_label(
        self,
        scan_id: int,
        angle_deg: int,
        direction: str,
        annotator: str,
        config_hash: str,
        model_version: int | None = None,
        suggestion_deg: float | None = None,
        suggestion_std_deg: float | None = None,
        blind: bool = False,
        note: str | None = None,
    ) -> int:
        """Append a label event; it becomes the scan's current label.

        Args:
            scan_id: The scan.
            angle_deg: One of 0, 45, ..., 270 (degrees).
            direction: ``'tighten'`` or ``'loosen'``.
            annotator: Who.
            config_hash: The pipeline config the annotator was looking at.
            model_version: The model whose suggestion was available, if any.
            suggestion_deg: That suggestion (degrees), shown or hidden.
            suggestion_std_deg: Its uncertainty (degrees).
            blind: True when the suggestion was hidden until this label was in.
            note: Free text.

        Returns:
            The event id (monotonic in commit order).

        Raises:
            ValueError: Bad angle, direction or names.
            StoreError: No such scan, or the database cannot be written.
        """
        row = (
            int(scan_id), check_angle(angle_deg), check_direction(direction), check_name(annotator, "annotator"),
            utc_now(), check_name(config_hash, "config_hash"), None if model_version is None else int(model_version),
            check_opt_float(suggestion_deg, "suggestion_deg"),
            check_opt_float(suggestion_std_deg, "suggestion_std_deg", nonneg=True),
            int(bool(blind)), note,
        )  # fmt: skip
        with self._db.transaction() as db:
            self._require_scan(db, scan_id)
            cur = db.execute(
                """INSERT INTO label_events (scan_id, angle_deg, direction, annotator, created_at, config_hash,
                       model_version, suggestion_deg, suggestion_std_deg, blind, note, kind)
                   VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'label')""",
                row,
            )
        return inserted_id(cur)

    def _current_label(self, db: sqlite3.Connection, scan_id: int) -> LabelEvent | None:
        row = db.execute(f"SELECT {LABEL_FIELDS} FROM current_labels WHERE scan_id = ?", (int(scan_id),)).fetchone()
        return None if row is None else label_of(row)

    def current_label(self, scan_id: int) -> LabelEvent | None:
        """The scan's latest label event that has not been retracted, or None."""
        with self._db.read() as db:
            return self._current_label(db, scan_id)

    def undo_label(self, scan_id: int, annotator: str, *, expected_event_id: int | None = None) -> LabelEvent | None:
        """Retract the scan's current label (append a ``'retract'`` event).

        Repeated undos walk back through earlier labels; redo is a new ``add_label``.

        Args:
            scan_id: The scan.
            annotator: Who undoes.
            expected_event_id: Only undo if the current label is still this event (so a browser
                undoes its own label, not one another browser wrote meanwhile).

        Returns:
            The label event undone, or None when there was nothing (or not the expected one).
        """
        check_name(annotator, "annotator")
        with self._db.transaction() as db:
            cur = self._current_label(db, scan_id)
            if cur is None or (expected_event_id is not None and cur.id != expected_event_id):
                return None
            db.execute(
                """INSERT INTO label_events (scan_id, angle_deg, direction, annotator, created_at, config_hash,
                       model_version, kind, retracts) VALUES (?, ?, ?, ?, ?, ?, ?, 'retract', ?)""",
                (cur.scan_id, cur.angle_deg, cur.direction, annotator, utc_now(), cur.config_hash, cur.model_version,
                 cur.id),
            )  # fmt: skip
        return cur

    def label_history(self, scan_id: int) -> list[LabelEvent]:
        """Every label and retract event of the scan, oldest first."""
        with self._db.read() as db:
            rows = db.execute(
                f"SELECT {LABEL_FIELDS} FROM label_events WHERE scan_id = ? ORDER BY id", (int(scan_id),)
            ).fetchall()
        return [label_of(r) for r in rows]

    # -- flags -------------------------------------------------------------------------------
    def add_flag(
        self,
        scan_id: int,
        flag: str,
        annotator: str,
        reason: str | None = None,
        *,
        clears: str | None = None,
    ) -> int:
        """Append a flag event.

        Args:
            scan_id: The scan.
            flag: ``'unsure'``, ``'bad_scan'`` (give a reason), or ``'clear'``.
            annotator: Who.
            reason: Why (e.g. "half the clip occluded").
            clears: With ``'clear'``: lower only this flag; None lowers all.

        Returns:
            The event id.
        """
        if flag not in (*FLAGS, "clear"):
            raise ValueError(f"flag must be one of {(*FLAGS, 'clear')}, got {flag!r}")
        if clears is not None and (flag != "clear" or clears not in FLAGS):
            raise ValueError(f"clears={clears!r} needs flag='clear' and one of {FLAGS}")
        row = (int(scan_id), flag, clears, reason, check_name(annotator, "annotator"), utc_now())
        with self._db.transaction() as db:
            self._require_scan(db, scan_id)
            cur = db.execute(
                "INSERT INTO flag_events (scan_id, flag, clears, reason, annotator, created_at) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                row,
            )
        return inserted_id(cur)

    def current_flags(self, scan_id: int) -> dict[str, FlagEvent]:
        """The flags raised and not cleared: flag -> the event that raised it last."""
        with self._db.read() as db:
            rows = db.execute(
                f"SELECT {FLAG_FIELDS} FROM current_flags WHERE scan_id = ? ORDER BY flag", (int(scan_id),)
            ).fetchall()
        return {r[2]: FlagEvent(*r) for r in rows}

    def flag_history(self, scan_id: int) -> list[FlagEvent]:
        """Every flag event of the scan, oldest first."""
        with self._db.read() as db:
            rows = db.execute(
                f"SELECT {FLAG_FIELDS} FROM flag_events WHERE scan_id = ? ORDER BY id", (int(scan_id),)
            ).fetchall()
        return [FlagEvent(*r) for r in rows]


__all__ = ["EventsMixin"]
