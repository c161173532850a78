"""``LabelStore`` part: the line (issue 10): fasteners by position, inspections, batch estimates.

A fastener on the line is identified by its ``key``: an explicit fastener id, or its position
(``LinePosition.key()``: line / track / kilometre point / sleeper / side / position). Every
inspection run (``cpd-viewer batch``) records which scan shows which fastener
(``inspection_scans``) and, per scan content, the active model's estimate or the stage that
failed (``scan_estimates``, keyed by scan, model version and feature key, so a scan that appears
in two inspections is estimated once). The inspection row names the model version and feature
key of its last batch: :meth:`LineMixin.inspection_rows` joins the estimates of those.

A fastener's reference scan is the store's one record of references (``store.references``:
``set_reference``, keyed by the fastener id its scans carry, which is the line key); the
reference-relative estimate is stored beside the absolute one (``relative_*`` columns, by the
batch or :meth:`LineMixin.put_relative_estimates`).

All writes go through the one writer of a batch (the parent process); each call is one
transaction (group several with ``LabelStore.transaction()``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from cpd_viewer.errors import StoreError

from ._base import StoreBase, check_name, check_opt_float
from ._sqlite import utc_now

POSITION_FIELDS: tuple[str, ...] = ("line", "track", "km", "sleeper", "side", "position")
"""Where a fastener is: line, track, kilometre point (km), sleeper number, side (rail), position."""


@dataclass(frozen=True)
class LinePosition:
    """A fastener's place on the line (any field may be unknown)."""

    line: str | None = None
    track: str | None = None
    km: float | None = None
    """Kilometre point (km)."""
    sleeper: int | None = None
    side: str | None = None
    """The rail: e.g. 'left' / 'right' in the direction of the kilometres."""
    position: str | None = None
    """Which fastener of the rail seat: e.g. 'field' / 'gauge'."""

    def __post_init__(self) -> None:
        if self.km is not None and not math.isfinite(float(self.km)):
            raise ValueError(f"km must be finite, got {self.km!r}")

    @property
    def known(self) -> bool:
        """True when at least one field is given."""
        return any(getattr(self, f) is not None for f in POSITION_FIELDS)

    def key(self) -> str:
        """The identity of the fastener at this position: ``line/track/km/sleeper/side/position``
        (the kilometre point to the millimetre; unknown fields empty)."""
        km = "" if self.km is None else f"{float(self.km):.6f}"
        parts = [
            self.line,
            self.track,
            km,
            None if self.sleeper is None else str(self.sleeper),
            self.side,
            self.position,
        ]
        return "/".join("" if p is None else str(p) for p in parts)

    def label(self) -> str:
        """For people: ``L1 T1 km 12.3456 sleeper 17 left field``."""
        out = []
        if self.line is not None:
            out.append(str(self.line))
        if self.track is not None:
            out.append(f"track {self.track}")
        if self.km is not None:
            out.append(f"km {float(self.km):.4f}")
        if self.sleeper is not None:
            out.append(f"sleeper {self.sleeper}")
        out += [str(p) for p in (self.side, self.position) if p is not None]
        return " ".join(out) or "(no position)"


@dataclass(frozen=True)
class LineFastener:
    """One physical fastener (a row of ``line_fasteners``)."""

    id: int
    key: str
    position: LinePosition
    reference_scan_id: int | None
    """Its reference scan (``store.references``), or None."""
    created_at: str


@dataclass(frozen=True)
class Inspection:
    """One inspection run (a row of ``inspections``)."""

    id: str
    inspected_at: str | None
    """When the line was scanned (ISO 8601 as given), else None."""
    created_at: str
    source: str | None
    note: str | None
    model_version: int | None
    """The model of its last batch (its estimates)."""
    config_hash: str | None
    feature_key: str | None
    batch_at: str | None
    """When its last batch finished."""


@dataclass(frozen=True)
class ScanEstimate:
    """A batch's result for one scan: the estimate, or the stage that failed."""

    scan_id: int
    model_version: int
    feature_key: str
    ok: bool
    failed_stage: str | None = None
    message: str | None = None
    angle_deg: float | None = None
    std_deg: float | None = None
    """Ensemble spread (degrees)."""
    flags: tuple[str, ...] = ()
    """Warnings the features carry (``featuresets.feature_flags``)."""
    reference_scan_id: int | None = None
    relative_angle_deg: float | None = None
    """The reference-relative estimate (None until a method that compares with the fastener's
    reference scan made one)."""
    relative_std_deg: float | None = None
    relative_method: str | None = None
    created_at: str = ""


@dataclass(frozen=True)
class InspectionRow:
    """One fastener of an inspection: where it is, its scan, and the estimate (None: not yet)."""

    inspection_id: str
    fastener: LineFastener
    scan_id: int
    scan_path: str
    sha256: str
    scanned_at: str | None
    estimate: ScanEstimate | None = field(default=None)


_REF_SQL = (
    "(SELECT CAST(json_extract(st.value, '$.scan_id') AS INTEGER) FROM settings st "
    "WHERE st.key = 'reference:' || f.key)"
)
_FASTENER_COLS = f"f.id, f.key, f.line, f.track, f.km, f.sleeper, f.side, f.position, {_REF_SQL}, f.created_at"
_INSPECTION_COLS = "id, inspected_at, created_at, source, note, model_version, config_hash, feature_key, batch_at"
_ESTIMATE_COLS = (
    "e.scan_id, e.model_version, e.feature_key, e.ok, e.failed_stage, e.message, e.angle_deg, e.std_deg, e.flags, "
    "e.reference_scan_id, e.relative_angle_deg, e.relative_std_deg, e.relative_method, e.created_at"
)
_ORDER = "f.line, f.track, f.km IS NULL, f.km, f.sleeper, f.side, f.position, f.key"


def _fastener_of(r: Sequence[Any]) -> LineFastener:
    return LineFastener(r[0], r[1], LinePosition(*r[2:8]), r[8], r[9])


def _estimate_of(r: Sequence[Any]) -> ScanEstimate:
    return ScanEstimate(r[0], r[1], r[2], bool(r[3]), r[4], r[5], r[6], r[7], tuple(json.loads(r[8])), *r[9:14])


def _inspection_of(r: Sequence[Any]) -> Inspection:
    return Inspection(*r)


def _opt_str(v: Any) -> str | None:
    return None if v is None or (isinstance(v, str) and not v.strip()) else str(v)


class LineMixin(StoreBase):
    """Fasteners on the line, inspections, the scans of an inspection and batch estimates."""

    # -- fasteners ---------------------------------------------------------------------------
    def put_line_fasteners(self, fasteners: Iterable[tuple[str, LinePosition]]) -> dict[str, int]:
        """Register fasteners by key (idempotent), in one transaction; returns key -> id.

        A known key keeps its id; position fields given now replace the stored ones (a survey
        may add the kilometre point later), unknown (None) fields keep theirs.
        """
        rows = []
        for key, pos in fasteners:
            rows.append((check_name(key, "fastener key"), pos))
        now = utc_now()
        out: dict[str, int] = {}
        with self._db.transaction() as db:
            for key, pos in rows:
                vals = [
                    _opt_str(pos.line),
                    _opt_str(pos.track),
                    None if pos.km is None else float(pos.km),
                    None if pos.sleeper is None else int(pos.sleeper),
                    _opt_str(pos.side),
                    _opt_str(pos.position),
                ]
                db.execute(
                    f"""INSERT INTO line_fasteners (key, {", ".join(POSITION_FIELDS)}, created_at)
                        VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (key) DO UPDATE SET
                        {", ".join(f"{c} = coalesce(excluded.{c}, {c})" for c in POSITION_FIELDS)}""",
                    (key, *vals, now),
                )
                out[key] = int(db.execute("SELECT id FROM line_fasteners WHERE key = ?", (key,)).fetchone()[0])
        return out

    def line_fasteners(self) -> list[LineFastener]:
        """Every fastener, in line order (line, track, km, sleeper, side, position)."""
        with self._db.read() as db:
            return [
                _fastener_of(r) for r in db.execute(f"SELECT {_FASTENER_COLS} FROM line_fasteners f ORDER BY {_ORDER}")
            ]

    def line_fastener(self, key_or_id: str | int) -> LineFastener | None:
        """One fastener by key (str) or id (int), or None."""
        col = "id" if isinstance(key_or_id, int) else "key"
        with self._db.read() as db:
            r = db.execute(f"SELECT {_FASTENER_COLS} FROM line_fasteners f WHERE f.{col} = ?", (key_or_id,)).fetchone()
        return None if r is None else _fastener_of(r)

    # -- inspections -------------------------------------------------------------------------
    def put_inspection(
        self,
        inspection_id: str,
        *,
        inspected_at: str | None = None,
        source: str | None = None,
        note: str | None = None,
    ) -> Inspection:
        """Create an inspection (or return the existing one; a time/source/note given now fills
        what it lacked)."""
        check_name(inspection_id, "inspection id")
        with self._db.transaction() as db:
            db.execute(
                """INSERT INTO inspections (id, inspected_at, created_at, source, note) VALUES (?, ?, ?, ?, ?)
                   ON CONFLICT (id) DO UPDATE SET inspected_at = coalesce(inspected_at, excluded.inspected_at),
                   source = coalesce(source, excluded.source), note = coalesce(note, excluded.note)""",
                (inspection_id, _opt_str(inspected_at), utc_now(), _opt_str(source), _opt_str(note)),
            )
            row = db.execute(f"SELECT {_INSPECTION_COLS} FROM inspections WHERE id = ?", (inspection_id,)).fetchone()
        return _inspection_of(row)

    def set_inspection_batch(
        self, inspection_id: str, *, model_version: int, config_hash: str, feature_key: str, finished: bool = False
    ) -> None:
        """Record the model, config and feature key of the inspection's batch (whose estimates
        it shows); ``finished`` also stamps ``batch_at`` (the batch ran to the end)."""
        with self._db.transaction() as db:
            cur = db.execute(
                """UPDATE inspections SET model_version = ?, config_hash = ?, feature_key = ?,
                   batch_at = CASE WHEN ? THEN ? ELSE batch_at END WHERE id = ?""",
                (int(model_version), config_hash, feature_key, int(bool(finished)), utc_now(), inspection_id),
            )
            if cur.rowcount != 1:
                raise StoreError(f"{self.path}: no inspection {inspection_id!r}")

    def get_inspection(self, inspection_id: str) -> Inspection | None:
        """One inspection, or None."""
        with self._db.read() as db:
            r = db.execute(f"SELECT {_INSPECTION_COLS} FROM inspections WHERE id = ?", (inspection_id,)).fetchone()
        return None if r is None else _inspection_of(r)

    def list_inspections(self) -> list[Inspection]:
        """Every inspection, oldest first (by inspection time, then creation)."""
        with self._db.read() as db:
            rows = db.execute(
                f"SELECT {_INSPECTION_COLS} FROM inspections "
                "ORDER BY coalesce(inspected_at, created_at), created_at, id"
            ).fetchall()
        return [_inspection_of(r) for r in rows]

    def previous_inspection(self, inspection_id: str) -> Inspection | None:
        """The inspection just before this one in ``list_inspections`` order, or None."""
        ins = self.list_inspections()
        ids = [i.id for i in ins]
        if inspection_id not in ids:
            raise StoreError(f"{self.path}: no inspection {inspection_id!r}")
        k = ids.index(inspection_id)
        return ins[k - 1] if k > 0 else None

    def put_inspection_scans(self, inspection_id: str, rows: Iterable[tuple[int, int, str | None]]) -> int:
        """Record ``(fastener_id, scan_id, scanned_at)`` of an inspection (a re-scan of a fastener
        replaces its scan), in one transaction."""
        now = utc_now()
        data = [(inspection_id, int(f), int(s), _opt_str(t), now) for f, s, t in rows]
        with self._db.transaction() as db:
            if db.execute("SELECT 1 FROM inspections WHERE id = ?", (inspection_id,)).fetchone() is None:
                raise StoreError(f"{self.path}: no inspection {inspection_id!r}")
            db.executemany(
                """INSERT INTO inspection_scans (inspection_id, fastener_id, scan_id, scanned_at, recorded_at)
                   VALUES (?, ?, ?, ?, ?) ON CONFLICT (inspection_id, fastener_id) DO UPDATE SET
                   scan_id = excluded.scan_id, scanned_at = excluded.scanned_at, recorded_at = excluded.recorded_at""",
                data,
            )
        return len(data)

    # -- estimates ---------------------------------------------------------------------------
    def put_scan_estimates(self, estimates: Iterable[ScanEstimate]) -> int:
        """Store batch results (replacing a scan's earlier result of the same model and key),
        in one transaction. Relative columns left None keep what an existing row has."""
        now = utc_now()
        rows = []
        for e in estimates:
            if e.ok != (e.failed_stage is None):
                raise ValueError(f"scan {e.scan_id}: give failed_stage exactly when ok is False")
            a = check_opt_float(e.angle_deg, "angle_deg")
            if e.ok and a is None:
                raise ValueError(f"scan {e.scan_id}: an ok estimate needs angle_deg")
            rows.append(
                (
                    int(e.scan_id),
                    int(e.model_version),
                    check_name(e.feature_key, "feature_key"),
                    int(e.ok),
                    e.failed_stage,
                    e.message,
                    a,
                    check_opt_float(e.std_deg, "std_deg", nonneg=True),
                    json.dumps(list(e.flags)),
                    e.reference_scan_id,
                    check_opt_float(e.relative_angle_deg, "relative_angle_deg"),
                    check_opt_float(e.relative_std_deg, "relative_std_deg", nonneg=True),
                    e.relative_method,
                    now,
                )
            )
        with self._db.transaction() as db:
            db.executemany(
                """INSERT INTO scan_estimates (scan_id, model_version, feature_key, ok, failed_stage, message,
                       angle_deg, std_deg, flags, reference_scan_id, relative_angle_deg, relative_std_deg,
                       relative_method, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
                   ON CONFLICT (scan_id, model_version, feature_key) DO UPDATE SET ok = excluded.ok,
                       failed_stage = excluded.failed_stage, message = excluded.message, angle_deg = excluded.angle_deg,
                       std_deg = excluded.std_deg, flags = excluded.flags,
                       reference_scan_id = coalesce(excluded.reference_scan_id, reference_scan_id),
                       relative_angle_deg = coalesce(excluded.relative_angle_deg, relative_angle_deg),
                       relative_std_deg = coalesce(excluded.relative_std_deg, relative_std_deg),
                       relative_method = coalesce(excluded.relative_method, relative_method),
                       created_at = excluded.created_at""",
                rows,
            )
        return len(rows)

    def put_relative_estimates(
        self,
        model_version: int,
        feature_key: str,
        method: str,
        rows: Iterable[tuple[int, int, float, float | None]],
    ) -> int:
        """Store reference-relative estimates beside the absolute ones:
        ``(scan_id, reference_scan_id, angle_deg, std_deg)`` of scans that have an estimate row.

        Raises:
            StoreError: A scan without an estimate of that model and key.
        """
        data = [
            (
                int(r),
                check_opt_float(a, "relative angle_deg"),
                check_opt_float(s, "relative std_deg", nonneg=True),
                check_name(method, "method"),
                int(sid),
                int(model_version),
                feature_key,
            )
            for sid, r, a, s in rows
        ]
        with self._db.transaction() as db:
            for d in data:
                cur = db.execute(
                    """UPDATE scan_estimates SET reference_scan_id = ?, relative_angle_deg = ?, relative_std_deg = ?,
                       relative_method = ? WHERE scan_id = ? AND model_version = ? AND feature_key = ?""",
                    d,
                )
                if cur.rowcount != 1:
                    raise StoreError(f"{self.path}: scan {d[4]} has no estimate of model v{model_version}")
        return len(data)

    def scan_estimates(
        self, model_version: int, feature_key: str, scan_ids: Iterable[int] | None = None
    ) -> dict[int, ScanEstimate]:
        """scan id -> the estimate of one model under one feature key (all, or the scans given)."""
        sql = f"SELECT {_ESTIMATE_COLS} FROM scan_estimates e WHERE e.model_version = ? AND e.feature_key = ?"
        with self._db.read() as db:
            rows = db.execute(sql, (int(model_version), feature_key)).fetchall()
        out = {r[0]: _estimate_of(r) for r in rows}
        if scan_ids is not None:
            want = set(map(int, scan_ids))
            out = {k: v for k, v in out.items() if k in want}
        return out

    # -- the inspection's view ---------------------------------------------------------------
    def inspection_rows(
        self, inspection_id: str, *, model_version: int | None = None, feature_key: str | None = None
    ) -> list[InspectionRow]:
        """Every fastener of an inspection in line order, with its scan and estimate.

        Args:
            inspection_id: The inspection.
            model_version, feature_key: Whose estimates (default: the inspection's last batch).

        Raises:
            StoreError: No such inspection.
        """
        with self._db.read() as db:
            ins = db.execute(f"SELECT {_INSPECTION_COLS} FROM inspections WHERE id = ?", (inspection_id,)).fetchone()
            if ins is None:
                raise StoreError(f"{self.path}: no inspection {inspection_id!r}")
            mv = ins[5] if model_version is None else int(model_version)
            fk = ins[7] if feature_key is None else feature_key
            rows = db.execute(
                f"""SELECT {_FASTENER_COLS}, i.scan_id, s.path, s.sha256, i.scanned_at, {_ESTIMATE_COLS}
                    FROM inspection_scans i JOIN line_fasteners f ON f.id = i.fastener_id
                    JOIN scans s ON s.id = i.scan_id
                    LEFT JOIN scan_estimates e ON e.scan_id = i.scan_id AND e.model_version = ? AND e.feature_key = ?
                    WHERE i.inspection_id = ? ORDER BY {_ORDER}""",
                (mv, fk, inspection_id),
            ).fetchall()
        out = []
        for r in rows:
            est = None if r[14] is None else _estimate_of(r[14:28])
            out.append(InspectionRow(inspection_id, _fastener_of(r[:10]), r[10], r[11], r[12], r[13], est))
        return out

    def fastener_history(self, fastener_id: int) -> list[tuple[Inspection, int, ScanEstimate | None]]:
        """A fastener through the inspections, oldest first: (inspection, scan id, its estimate
        under that inspection's model and key, or None)."""
        out = []
        with self._db.read() as db:
            rows = db.execute(
                f"""SELECT {", ".join("n." + c.strip() for c in _INSPECTION_COLS.split(","))},
                    i.scan_id, {_ESTIMATE_COLS}
                    FROM inspection_scans i JOIN inspections n ON n.id = i.inspection_id
                    LEFT JOIN scan_estimates e ON e.scan_id = i.scan_id AND e.model_version = n.model_version
                         AND e.feature_key = n.feature_key
                    WHERE i.fastener_id = ?
                    ORDER BY coalesce(n.inspected_at, n.created_at), n.created_at, n.id""",
                (int(fastener_id),),
            ).fetchall()
        for r in rows:
            out.append((_inspection_of(r[:9]), r[9], None if r[10] is None else _estimate_of(r[10:24])))
        return out

    def inspection_scan_paths(self, inspection_id: str) -> dict[str, int]:
        """Scan path (as stored) -> scan id of an inspection's scans."""
        with self._db.read() as db:
            return dict(
                db.execute(
                    "SELECT s.path, s.id FROM inspection_scans i JOIN scans s ON s.id = i.scan_id "
                    "WHERE i.inspection_id = ?",
                    (inspection_id,),
                ).fetchall()
            )


def positions_from_mapping(row: Mapping[str, Any]) -> LinePosition:
    """A ``LinePosition`` from a manifest row (strings; empty = unknown).

    Raises:
        ValueError: A ``km`` or ``sleeper`` that is not a number (the message names the column).
    """

    def num(name: str, kind: type) -> Any:
        v = row.get(name)
        if v is None or (isinstance(v, str) and not v.strip()):
            return None
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a number, got {v!r}") from None
        if not math.isfinite(x):
            raise ValueError(f"{name} must be finite, got {v!r}")
        if kind is int:
            if not x.is_integer():
                raise ValueError(f"{name} must be a whole number, got {v!r}")
            return int(x)
        return x

    return LinePosition(
        _opt_str(row.get("line")),
        _opt_str(row.get("track")),
        num("km", float),
        num("sleeper", int),
        _opt_str(row.get("side")),
        _opt_str(row.get("position")),
    )


__all__ = [
    "POSITION_FIELDS", "Inspection", "InspectionRow", "LineFastener", "LineMixin", "LinePosition", "ScanEstimate",
    "positions_from_mapping",
]  # fmt: skip
