"""``LabelStore``: the workspace database (scans, label and flag history, models, predictions).

One SQLite file per workspace (``WORKSPACE/cpd_viewer.sqlite``) shared by every browser tab,
thread and process: WAL mode, foreign keys, a busy timeout, and one ``BEGIN IMMEDIATE``
transaction per write behind a lock (``_sqlite.Database``). The label and flag histories are
append-only (triggers refuse UPDATE and DELETE): a correction is a new label, an undo is a
``'retract'`` event that cancels the latest label. Schema: ``cpd_viewer.store.schema``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import sqlite3
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.atomic import atomic_write
from cpd_viewer.errors import StoreError

from ._sqlite import Database, utc_now
from .features import dumps_json, sha256_file
from .records import (
    Counts,
    FlagEvent,
    LabelEvent,
    ModelRecord,
    Prediction,
    Scan,
    ScanFilter,
    ScanRow,
    StageStatus,
    TrainingRow,
)
from .schema import ANGLES_DEG, APPLICATION_ID, DIRECTIONS, FLAGS, MIGRATIONS

if TYPE_CHECKING:
    from .features import FeatureCache

DB_FILE = "cpd_viewer.sqlite"
"""The database file name inside a workspace directory."""
ACTIVE_MODEL_KEY = "active_model_version"

FeaturesLookup = Callable[[str], npt.ArrayLike | None] | Mapping[str, npt.ArrayLike]
"""sha256 -> feature vector (or None when the scan has none)."""

_SCAN_COLS = "s.id, s.path, s.sha256, s.fastener_id, s.fastener_type, s.units, s.n_points, s.added_at, s.source, s.meta"
_LABEL_FIELDS = (
    "id, scan_id, kind, angle_deg, direction, annotator, created_at, config_hash, model_version, "
    "suggestion_deg, suggestion_std_deg, blind, note, retracts"
)
_FLAG_FIELDS = "id, scan_id, flag, clears, reason, annotator, created_at"
_MODEL_FIELDS = "version, created_at, config_hash, trainer, n_labels, metrics, path, training_set_id, note"
_CSV_COLUMNS = (
    "scan_id", "sha256", "path", "fastener_id", "fastener_type", "units", "angle_deg", "state", "direction",
    "annotator", "labelled_at", "config_hash", "model_version", "suggestion_deg", "suggestion_std_deg", "blind",
    "note", "flags", "flag_reasons",
)  # fmt: skip


def _prefixed(alias: str, names: str) -> str:
    return ", ".join(f"{alias}.{n.strip()}" for n in names.split(","))


def _scan(row: Sequence[Any]) -> Scan:
    return Scan(*row[:9], meta=json.loads(row[9]))


def _label(row: Sequence[Any]) -> LabelEvent:
    r = list(row)
    r[11] = bool(r[11])
    return LabelEvent(*r)


def _model(row: Sequence[Any]) -> ModelRecord:
    v, created, cfg, trainer, n, metrics, path, ts, note = row
    return ModelRecord(v, created, cfg, trainer, n, json.loads(metrics), path, ts, note)


def _angle(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"angle_deg must be one of {ANGLES_DEG}, got {value!r}")
    if value not in ANGLES_DEG:
        raise ValueError(f"angle_deg must be one of {ANGLES_DEG}, got {value!r}")
    return int(value)


def _direction(value: Any) -> str:
    if value not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {value!r}")
    return str(value)


def _name(value: Any, what: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    return value


def _opt_float(value: Any, what: str, *, nonneg: bool = False) -> float | None:
    if value is None:
        return None
    x = float(value)
    if not math.isfinite(x) or (nonneg and x < 0):
        raise ValueError(f"{what} must be finite{' and >= 0' if nonneg else ''}, got {value!r}")
    return x


def _sha(value: Any) -> str:
    if not (isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value)):
        raise ValueError(f"sha256 must be 64 lowercase hex digits, got {value!r}")
    return value


@dataclass(frozen=True)
class TrainingArrays:
    """Current labels joined with cached features: what a model is fitted on."""

    X: np.ndarray
    """Shape (n, p) float32 features."""
    y: np.ndarray
    """Shape (n,) float64 bolt angles (degrees)."""
    groups: np.ndarray
    """Shape (n,) str: fastener id (``"scan<id>"`` when unknown), for fastener-grouped splits."""
    directions: np.ndarray
    """Shape (n,) str: 'tighten' / 'loosen'."""
    scan_ids: np.ndarray
    """Shape (n,) int64."""
    training_set_id: str
    """16 hex digits identifying the (scan content, label) set used."""
    excluded: dict[int, str]
    """Labelled scans left out: scan id -> reason (pipeline failure, features not computed)."""


@dataclass(frozen=True)
class ImportReport:
    """What ``import_labels_csv`` did."""

    scans_added: int
    labels_added: int
    unchanged: int
    """Rows whose scan already had that label."""


@dataclass(frozen=True)
class SyncReport:
    """What ``sync_from_cache`` did."""

    indexed: int
    """Scans with features under the config."""
    failed: int
    """Scans whose pipeline failed (now in ``stage_status``)."""
    not_in_workspace: int
    """Cache entries of scans this workspace does not have."""


class LabelStore:
    """The workspace database. Thread-safe; several processes may open the same file.

    Args:
        path: The SQLite file (``WORKSPACE/cpd_viewer.sqlite``); created with the current schema
            when missing. Older schemas are migrated on open, all or nothing.
        create: When False, a missing file is an error.
        busy_timeout_ms: How long a write waits for another process's transaction.

    Raises:
        StoreError: Not a SQLite file, corrupt, another program's database, a newer schema, or a
            failed migration: one line naming the file.

    Example:
        >>> store = LabelStore(workspace / "cpd_viewer.sqlite")
        >>> scan_id = store.add_scan("scans/f01_090.pcd", fastener_id="f01")
        >>> store.add_label(scan_id, 90, "tighten", annotator="ann", config_hash=cfg_hash)
    """

    def __init__(self, path: str | Path, *, create: bool = True, busy_timeout_ms: int = 30_000) -> None:
        self.path = Path(path)
        self._db = Database(
            self.path,
            kind="labels database",
            application_id=APPLICATION_ID,
            migrations=MIGRATIONS,
            synchronous="FULL",  # labels are people's work: fsync every commit
            busy_timeout_ms=busy_timeout_ms,
            create=create,
        )

    @classmethod
    def in_workspace(cls, workspace: str | Path, **kwargs: Any) -> LabelStore:
        """Open ``workspace/cpd_viewer.sqlite``."""
        return cls(Path(workspace) / DB_FILE, **kwargs)

    # -- housekeeping ------------------------------------------------------------------------
    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """Group several store calls into one atomic write (nested calls become savepoints).

        Example:
            >>> with store.transaction():
            ...     store.add_label(scan_id, 90, "tighten", annotator="ann", config_hash=h)
            ...     store.add_flag(scan_id, "clear", annotator="ann")
        """
        with self._db.transaction() as db:
            yield db

    @property
    def schema_version(self) -> int:
        """``PRAGMA user_version`` (``schema.SCHEMA_VERSION`` once opened)."""
        return self._db.schema_version

    def integrity_check(self) -> str:
        """``"ok"`` when the file is sound, else SQLite's findings."""
        return self._db.integrity_check()

    def backup(self, path: str | Path) -> Path:
        """A consistent single-file copy via ``Connection.backup`` (temporary name, then rename)."""
        return self._db.backup(path)

    def close(self) -> None:
        """Close the connection."""
        self._db.close()

    def __enter__(self) -> LabelStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LabelStore({str(self.path)!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickling (e.g. to a spawned worker) re-opens the database by path in the receiving process."""
        return (LabelStore, (self.path,))

    def _require_scan(self, db: sqlite3.Connection, scan_id: int) -> None:
        if db.execute("SELECT 1 FROM scans WHERE id = ?", (int(scan_id),)).fetchone() is None:
            raise StoreError(f"{self.path}: no scan with id {scan_id}")

    # -- scans -------------------------------------------------------------------------------
    def add_scan(
        self,
        path: str | Path,
        sha256: str | None = None,
        *,
        fastener_id: str | None = None,
        fastener_type: str | None = None,
        units: str | None = None,
        n_points: int | None = None,
        source: str | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> int:
        """Register a scan; idempotent by content.

        Args:
            path: The scan file, preferably relative to the workspace (see ``resolve``).
            sha256: Content hash; computed from the file (``sha256_file``) when None.
            fastener_id: The physical fastener (group for grouped splits).
            fastener_type: E.g. ``"WJ-8"``.
            units: Units of the file as imported ("m"/"mm"), None to infer at load time.
            n_points: Point count, if known.
            source: The import batch.
            meta: JSON-able extras, e.g. synthetic truth ``{"true_angle_deg": 90.0}``.

        Returns:
            The scan id: the existing one when a scan with this content is already there (its
            stored path and metadata are kept).
        """
        return self.add_scans(
            [dict(path=path, sha256=sha256, fastener_id=fastener_id, fastener_type=fastener_type, units=units,
                  n_points=n_points, source=source, meta=meta)]
        )[0]  # fmt: skip

    def add_scans(self, scans: Iterable[Mapping[str, Any]]) -> list[int]:
        """``add_scan`` for many scans (keyword dicts) in one transaction; returns their ids in order."""
        rows = []
        for s in scans:
            unknown = set(s) - {"path", "sha256", "fastener_id", "fastener_type", "units", "n_points", "source", "meta"}
            if unknown:
                raise ValueError(f"unknown scan field(s): {', '.join(sorted(unknown))}")
            path = str(s["path"])
            sha = s.get("sha256") or sha256_file(self.resolve(path))
            n_points = s.get("n_points")
            if n_points is not None and int(n_points) < 0:
                raise ValueError(f"n_points must be >= 0, got {n_points}")
            rows.append(
                (path, _sha(sha), s.get("fastener_id"), s.get("fastener_type"), s.get("units"),
                 None if n_points is None else int(n_points), s.get("source"), dumps_json(dict(s.get("meta") or {})))
            )  # fmt: skip
        ids: list[int] = []
        now = utc_now()
        with self._db.transaction() as db:
            for r in rows:
                found = db.execute("SELECT id FROM scans WHERE sha256 = ?", (r[1],)).fetchone()
                if found is not None:
                    ids.append(found[0])
                    continue
                cur = db.execute(
                    """INSERT INTO scans (path, sha256, fastener_id, fastener_type, units, n_points, source, meta,
                                          added_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)""",
                    (*r, now),
                )
                ids.append(int(cur.lastrowid))
        return ids

    def get_scan(self, scan_id: int) -> Scan | None:
        """The scan with this id, or None."""
        with self._db.read() as db:
            row = db.execute(f"SELECT {_SCAN_COLS} FROM scans s WHERE s.id = ?", (int(scan_id),)).fetchone()
        return None if row is None else _scan(row)

    def scan_by_sha256(self, sha256: str) -> Scan | None:
        """The scan with this content, or None."""
        with self._db.read() as db:
            row = db.execute(f"SELECT {_SCAN_COLS} FROM scans s WHERE s.sha256 = ?", (sha256,)).fetchone()
        return None if row is None else _scan(row)

    def resolve(self, path: str | Path | Scan) -> Path:
        """Absolute path of a scan file: relative paths are relative to the workspace directory."""
        p = Path(path.path if isinstance(path, Scan) else path)
        return p if p.is_absolute() else self.path.parent / p

    def _resolve_filter(self, db: sqlite3.Connection, f: ScanFilter | str) -> tuple[ScanFilter, int | None]:
        flt = ScanFilter.preset(f) if isinstance(f, str) else f
        mv = flt.model_version
        if mv is None:
            row = db.execute("SELECT value FROM settings WHERE key = ?", (ACTIVE_MODEL_KEY,)).fetchone()
            mv = None if row is None else int(row[0])
        return flt, mv

    def _scan_query(
        self, flt: ScanFilter, mv: int | None, select: str, only_id: int | None = None
    ) -> tuple[str, list[Any]]:
        args: list[Any] = [mv]
        if flt.config_hash is not None:
            failure = """LEFT JOIN stage_status st ON st.scan_id = s.id AND st.ok = 0 AND st.config_hash = ?"""
            args.append(flt.config_hash)
        else:
            failure = """LEFT JOIN (SELECT scan_id, failed_stage, message, max(updated_at) AS t FROM stage_status
                                   WHERE ok = 0 GROUP BY scan_id) st ON st.scan_id = s.id"""
        where: list[str] = []
        if only_id is not None:
            where.append("s.id = ?")
            args.append(int(only_id))
        if flt.labelled is True:
            where.append("l.id IS NOT NULL")
        elif flt.labelled is False:
            where.append("l.id IS NULL")
        if flt.state_deg is not None:
            where.append("l.angle_deg = ?")
            args.append(flt.state_deg)
        if flt.direction is not None:
            where.append("l.direction = ?")
            args.append(flt.direction)
        if flt.flagged is not None:
            where.append(("" if flt.flagged else "NOT ") + "EXISTS (SELECT 1 FROM current_flags f WHERE f.scan_id = s.id)")
        if flt.flag is not None:
            where.append("EXISTS (SELECT 1 FROM current_flags f WHERE f.scan_id = s.id AND f.flag = ?)")
            args.append(flt.flag)
        if flt.exclude_bad_scans:
            where.append("NOT EXISTS (SELECT 1 FROM current_flags f WHERE f.scan_id = s.id AND f.flag = 'bad_scan')")
        if flt.disagree:
            where.append("abs(p.angle_deg - l.angle_deg) > ?")
            args.append(float(flt.threshold_deg))
        if flt.stage_failed:
            where.append("st.scan_id IS NOT NULL")
        if flt.fastener_id is not None:
            where.append("s.fastener_id = ?")
            args.append(flt.fastener_id)
        if flt.path_contains:
            where.append("instr(lower(s.path), lower(?)) > 0")
            args.append(flt.path_contains)
        order = {
            "id": "s.id",
            "uncertain": "p.std_deg IS NULL, p.std_deg DESC, s.id",
            "disagreement": "l.id IS NULL OR p.angle_deg IS NULL, abs(p.angle_deg - l.angle_deg) DESC, s.id",
        }[flt.order]
        sql = f"""SELECT {select} FROM scans s
                  LEFT JOIN current_labels l ON l.scan_id = s.id
                  LEFT JOIN predictions p ON p.scan_id = s.id AND p.model_version = ?
                  {failure}
                  {"WHERE " + " AND ".join(where) if where else ""}
                  ORDER BY {order}"""
        return sql, args

    def list_scans(self, filter: ScanFilter | str = "all", *, limit: int | None = None, offset: int = 0) -> list[ScanRow]:
        """The scan browser's list.

        Args:
            filter: A ``ScanFilter`` or a preset name: ``all``, ``unlabelled``, ``labelled``,
                ``flagged``, ``disagree`` (model and label differ by more than
                ``threshold_deg``), ``uncertain`` (largest prediction std first), ``stage_failed``,
                ``queue`` (unlabelled, not bad, most uncertain first). By state:
                ``ScanFilter(state_deg=90)``.
            limit: At most this many rows.
            offset: Skip this many rows first (paging).

        Returns:
            Rows in a stable order (ties broken by scan id).
        """
        return self._rows(filter, limit=limit, offset=offset)

    def scan_row(
        self, scan_id: int, *, model_version: int | None = None, config_hash: str | None = None
    ) -> ScanRow | None:
        """One scan's browser row (label, flags, prediction, failure) without listing them all."""
        rows = self._rows(ScanFilter(model_version=model_version, config_hash=config_hash), only_id=scan_id)
        return rows[0] if rows else None

    def _rows(
        self, filter: ScanFilter | str, *, limit: int | None = None, offset: int = 0, only_id: int | None = None
    ) -> list[ScanRow]:
        flags_sql = (
            "(SELECT group_concat(flag, ',') FROM (SELECT flag FROM current_flags f WHERE f.scan_id = s.id ORDER BY flag))"
        )
        select = (
            f"{_SCAN_COLS}, {_prefixed('l', _LABEL_FIELDS)}, p.angle_deg, p.std_deg, p.created_at, "
            f"{flags_sql}, st.failed_stage, st.message"
        )
        with self._db.read() as db:
            flt, mv = self._resolve_filter(db, filter)
            sql, args = self._scan_query(flt, mv, select, only_id)
            if limit is not None or offset:
                sql += " LIMIT ? OFFSET ?"
                args += [-1 if limit is None else int(limit), int(offset)]
            rows = db.execute(sql, args).fetchall()
        out = []
        for r in rows:
            label = None if r[10] is None else _label(r[10:24])
            pred = None if r[24] is None or mv is None else Prediction(r[0], mv, r[24], r[25], r[26])
            flags = tuple(r[27].split(",")) if r[27] else ()
            out.append(ScanRow(_scan(r[:10]), label, flags, pred, r[28], r[29]))
        return out

    def scan_ids(self, filter: ScanFilter | str = "all") -> list[int]:
        """Only the ids of ``list_scans(filter)``, in the same order (cheap: next/previous)."""
        with self._db.read() as db:
            flt, mv = self._resolve_filter(db, filter)
            sql, args = self._scan_query(flt, mv, "s.id")
            return [r[0] for r in db.execute(sql, args)]

    def counts(self, *, config_hash: str | None = None) -> Counts:
        """Totals for the progress counter: labelled/unlabelled, per state and direction, flags.

        Args:
            config_hash: Also count scans whose pipeline failed under this config.
        """
        with self._db.read() as db:
            total = db.execute("SELECT count(*) FROM scans").fetchone()[0]
            per_sd = {(a, d): 0 for a in ANGLES_DEG for d in DIRECTIONS}
            for a, d, n in db.execute("SELECT angle_deg, direction, count(*) FROM current_labels GROUP BY 1, 2"):
                per_sd[(a, d)] = n
            per_flag = dict.fromkeys(FLAGS, 0)
            per_flag.update(db.execute("SELECT flag, count(DISTINCT scan_id) FROM current_flags GROUP BY flag").fetchall())
            flagged = db.execute("SELECT count(DISTINCT scan_id) FROM current_flags").fetchone()[0]
            failed = None
            if config_hash is not None:
                failed = db.execute(
                    "SELECT count(*) FROM stage_status WHERE config_hash = ? AND ok = 0", (config_hash,)
                ).fetchone()[0]
        labelled = sum(per_sd.values())
        per_state = {a: sum(per_sd[(a, d)] for d in DIRECTIONS) for a in ANGLES_DEG}
        per_dir = {d: sum(per_sd[(a, d)] for a in ANGLES_DEG) for d in DIRECTIONS}
        return Counts(total, labelled, total - labelled, per_state, per_dir, per_sd, flagged, per_flag, failed)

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
            int(scan_id), _angle(angle_deg), _direction(direction), _name(annotator, "annotator"),
            utc_now(), _name(config_hash, "config_hash"), None if model_version is None else int(model_version),
            _opt_float(suggestion_deg, "suggestion_deg"), _opt_float(suggestion_std_deg, "suggestion_std_deg", nonneg=True),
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
        return int(cur.lastrowid)

    def _current_label(self, db: sqlite3.Connection, scan_id: int) -> LabelEvent | None:
        row = db.execute(f"SELECT {_LABEL_FIELDS} FROM current_labels WHERE scan_id = ?", (int(scan_id),)).fetchone()
        return None if row is None else _label(row)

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
        _name(annotator, "annotator")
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
                f"SELECT {_LABEL_FIELDS} FROM label_events WHERE scan_id = ? ORDER BY id", (int(scan_id),)
            ).fetchall()
        return [_label(r) for r in rows]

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
        row = (int(scan_id), flag, clears, reason, _name(annotator, "annotator"), utc_now())
        with self._db.transaction() as db:
            self._require_scan(db, scan_id)
            cur = db.execute(
                "INSERT INTO flag_events (scan_id, flag, clears, reason, annotator, created_at) VALUES (?, ?, ?, ?, ?, ?)",
                row,
            )
        return int(cur.lastrowid)

    def current_flags(self, scan_id: int) -> dict[str, FlagEvent]:
        """The flags raised and not cleared: flag -> the event that raised it last."""
        with self._db.read() as db:
            rows = db.execute(
                f"SELECT {_FLAG_FIELDS} FROM current_flags WHERE scan_id = ? ORDER BY flag", (int(scan_id),)
            ).fetchall()
        return {r[2]: FlagEvent(*r) for r in rows}

    def flag_history(self, scan_id: int) -> list[FlagEvent]:
        """Every flag event of the scan, oldest first."""
        with self._db.read() as db:
            rows = db.execute(
                f"SELECT {_FLAG_FIELDS} FROM flag_events WHERE scan_id = ? ORDER BY id", (int(scan_id),)
            ).fetchall()
        return [FlagEvent(*r) for r in rows]

    # -- configs -----------------------------------------------------------------------------
    def put_config(self, cfg: Any) -> str:
        """Record a pipeline config (a config dataclass); returns its hash (``config_hash``)."""
        from cpd_viewer.config import config_hash, config_to_dict

        h = config_hash(cfg)
        text = json.dumps(config_to_dict(cfg), sort_keys=True)
        with self._db.transaction() as db:
            row = db.execute("SELECT config FROM configs WHERE hash = ?", (h,)).fetchone()
            if row is None:
                db.execute("INSERT INTO configs (hash, config, created_at) VALUES (?, ?, ?)", (h, text, utc_now()))
            elif json.loads(row[0]) != json.loads(text):
                raise StoreError(f"{self.path}: config hash {h} already stored with a different config")
        return h

    def get_config(self, config_hash: str) -> dict[str, Any] | None:
        """The config JSON recorded under this hash, or None."""
        with self._db.read() as db:
            row = db.execute("SELECT config FROM configs WHERE hash = ?", (config_hash,)).fetchone()
        return None if row is None else json.loads(row[0])

    # -- models and predictions ------------------------------------------------------------
    def register_model(
        self,
        *,
        config_hash: str,
        trainer: str,
        n_labels: int,
        metrics: Mapping[str, Any] | None = None,
        path: str | Path | None = None,
        training_set_id: str | None = None,
        note: str | None = None,
        activate: bool = False,
    ) -> int:
        """Add a trained model to the registry.

        Args:
            config_hash: Pipeline config its features came from.
            trainer: E.g. ``"lm"``, ``"adam"``.
            n_labels: Training samples.
            metrics: JSON-able metrics (CV RMSE in degrees/states/mm, ...).
            path: The saved model file.
            training_set_id: ``TrainingArrays.training_set_id``.
            note: Free text.
            activate: Also make it the active model (same transaction).

        Returns:
            The new version: 1 + the highest ever registered.
        """
        row = (utc_now(), _name(config_hash, "config_hash"), _name(trainer, "trainer"), int(n_labels),
               dumps_json(dict(metrics or {})), None if path is None else str(path), training_set_id, note)  # fmt: skip
        if row[3] < 0:
            raise ValueError(f"n_labels must be >= 0, got {n_labels}")
        with self._db.transaction() as db:
            cur = db.execute(
                """INSERT INTO models (created_at, config_hash, trainer, n_labels, metrics, path, training_set_id, note)
                   VALUES (?, ?, ?, ?, ?, ?, ?, ?)""",
                row,
            )
            version = int(cur.lastrowid)
            if activate:
                self._set_setting(db, ACTIVE_MODEL_KEY, str(version))
        return version

    def get_model(self, version: int) -> ModelRecord | None:
        """One registered model, or None."""
        with self._db.read() as db:
            row = db.execute(f"SELECT {_MODEL_FIELDS} FROM models WHERE version = ?", (int(version),)).fetchone()
        return None if row is None else _model(row)

    def list_models(self) -> list[ModelRecord]:
        """Every registered model, oldest first."""
        with self._db.read() as db:
            return [_model(r) for r in db.execute(f"SELECT {_MODEL_FIELDS} FROM models ORDER BY version")]

    @staticmethod
    def _set_setting(db: sqlite3.Connection, key: str, value: str | None) -> None:
        if value is None:
            db.execute("DELETE FROM settings WHERE key = ?", (key,))
        else:
            db.execute(
                "INSERT INTO settings (key, value) VALUES (?, ?) ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                (key, value),
            )

    def set_active_model(self, version: int | None) -> None:
        """Choose the model used for suggestions (None: no model).

        Raises:
            StoreError: No such version.
        """
        with self._db.transaction() as db:
            known = version is None or db.execute("SELECT 1 FROM models WHERE version = ?", (int(version),)).fetchone()
            if not known:
                raise StoreError(f"{self.path}: no model version {version}")
            self._set_setting(db, ACTIVE_MODEL_KEY, None if version is None else str(int(version)))

    def get_active_model(self) -> ModelRecord | None:
        """The active model, or None."""
        with self._db.read() as db:
            row = db.execute(
                f"SELECT {_MODEL_FIELDS} FROM models WHERE version = "
                "(SELECT CAST(value AS INTEGER) FROM settings WHERE key = ?)",
                (ACTIVE_MODEL_KEY,),
            ).fetchone()
        return None if row is None else _model(row)

    def put_predictions(self, model_version: int, predictions: Iterable[tuple[int, float, float | None]]) -> int:
        """Store a model's estimates (replacing earlier ones of that model), in one transaction.

        Args:
            model_version: A registered model.
            predictions: ``(scan_id, angle_deg, std_deg)``; std may be None.

        Returns:
            How many rows were written.
        """
        now = utc_now()
        rows = []
        for scan_id, angle, std in predictions:
            a = _opt_float(angle, "predicted angle_deg")
            if a is None:
                raise ValueError(f"predicted angle_deg of scan {scan_id} is None")
            rows.append((int(scan_id), int(model_version), a, _opt_float(std, "std_deg", nonneg=True), now))
        with self._db.transaction() as db:
            if db.execute("SELECT 1 FROM models WHERE version = ?", (int(model_version),)).fetchone() is None:
                raise StoreError(f"{self.path}: no model version {model_version}")
            known = {r[0] for r in db.execute("SELECT id FROM scans")}
            unknown = sorted({r[0] for r in rows} - known)
            if unknown:
                raise StoreError(f"{self.path}: predictions for unknown scan id(s) {unknown[:5]}")
            db.executemany(
                """INSERT INTO predictions (scan_id, model_version, angle_deg, std_deg, created_at) VALUES (?, ?, ?, ?, ?)
                   ON CONFLICT (scan_id, model_version) DO UPDATE SET angle_deg = excluded.angle_deg,
                       std_deg = excluded.std_deg, created_at = excluded.created_at""",
                rows,
            )
        return len(rows)

    def get_predictions(self, model_version: int | None = None) -> dict[int, Prediction]:
        """scan id -> estimate of one model (the active one when None; empty without one)."""
        with self._db.read() as db:
            _, mv = self._resolve_filter(db, ScanFilter(model_version=model_version))
            rows = db.execute(
                "SELECT scan_id, model_version, angle_deg, std_deg, created_at FROM predictions WHERE model_version = ?",
                (mv,),
            ).fetchall()
        return {r[0]: Prediction(*r) for r in rows}

    def get_prediction(self, scan_id: int, model_version: int | None = None) -> Prediction | None:
        """One scan's estimate by one model (the active one when None)."""
        with self._db.read() as db:
            _, mv = self._resolve_filter(db, ScanFilter(model_version=model_version))
            row = db.execute(
                "SELECT scan_id, model_version, angle_deg, std_deg, created_at FROM predictions "
                "WHERE scan_id = ? AND model_version = ?",
                (int(scan_id), mv),
            ).fetchone()
        return None if row is None else Prediction(*row)

    # -- stage status and the feature index ----------------------------------------------
    def put_stage_status(
        self, scan_id: int, config_hash: str, *, ok: bool, failed_stage: str | None = None, message: str | None = None
    ) -> None:
        """Record whether the pipeline ran on a scan under a config (replaces the previous status)."""
        self.put_stage_statuses(config_hash, [(scan_id, ok, failed_stage, message)])

    def put_stage_statuses(
        self, config_hash: str, statuses: Iterable[tuple[int, bool, str | None, str | None]]
    ) -> int:
        """Many ``(scan_id, ok, failed_stage, message)`` under one config, in one transaction."""
        now = utc_now()
        rows = []
        for scan_id, ok, stage, message in statuses:
            if bool(ok) == (stage is not None):
                raise ValueError(f"scan {scan_id}: give failed_stage exactly when ok is False")
            rows.append((int(scan_id), _name(config_hash, "config_hash"), int(bool(ok)), stage, message, now))
        with self._db.transaction() as db:
            db.executemany(
                """INSERT INTO stage_status (scan_id, config_hash, ok, failed_stage, message, updated_at)
                   VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (scan_id, config_hash) DO UPDATE SET ok = excluded.ok,
                   failed_stage = excluded.failed_stage, message = excluded.message, updated_at = excluded.updated_at""",
                rows,
            )
        return len(rows)

    def get_stage_status(self, scan_id: int, config_hash: str) -> StageStatus | None:
        """The pipeline status of a scan under a config, or None when never run."""
        with self._db.read() as db:
            row = db.execute(
                "SELECT scan_id, config_hash, ok, failed_stage, message, updated_at FROM stage_status "
                "WHERE scan_id = ? AND config_hash = ?",
                (int(scan_id), config_hash),
            ).fetchone()
        return None if row is None else StageStatus(row[0], row[1], bool(row[2]), *row[3:])

    def sync_from_cache(self, cache: FeatureCache, config_hash: str) -> SyncReport:
        """Index a feature cache's entries for one config and record its failures as stage status.

        Workers write the cache; this makes the browser see what they did ("a stage failed"
        filter, features-present counts) in one transaction.
        """
        entries = cache.index(config_hash)
        now = utc_now()
        with self._db.transaction() as db:
            by_sha = dict(db.execute("SELECT sha256, id FROM scans").fetchall())
            indexed = failed = other = 0
            db.execute("DELETE FROM features WHERE config_hash = ?", (config_hash,))
            for sha, ok, n, stage, message, created_at in entries:
                scan_id = by_sha.get(sha)
                if scan_id is None:
                    other += 1
                    continue
                if ok:
                    indexed += 1
                    db.execute(
                        "INSERT INTO features (sha256, config_hash, n, path, created_at) VALUES (?, ?, ?, ?, ?)",
                        (sha, config_hash, n, str(cache.path), created_at),
                    )
                else:
                    failed += 1
                db.execute(
                    """INSERT INTO stage_status (scan_id, config_hash, ok, failed_stage, message, updated_at)
                       VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (scan_id, config_hash) DO UPDATE SET ok = excluded.ok,
                       failed_stage = excluded.failed_stage, message = excluded.message,
                       updated_at = excluded.updated_at""",
                    (scan_id, config_hash, int(ok), stage, message, now),
                )
        return SyncReport(indexed, failed, other)

    def features_indexed(self, config_hash: str) -> dict[str, int]:
        """sha256 -> feature length, for the scans whose features are cached under a config."""
        with self._db.read() as db:
            return dict(db.execute("SELECT sha256, n FROM features WHERE config_hash = ?", (config_hash,)).fetchall())

    # -- training and export -----------------------------------------------------------------
    def training_set(self, config_hash: str | None = None, *, include_unsure: bool = True) -> list[TrainingRow]:
        """Current labels usable for training, by scan id.

        Scans flagged ``bad_scan`` are excluded. Labels are physical truth, so labels made under
        any config count; with ``config_hash`` given, scans whose pipeline failed under that
        config (``stage_status``) are excluded too.

        Args:
            config_hash: The config to train under.
            include_unsure: Keep scans flagged ``unsure``.
        """
        where = ["NOT EXISTS (SELECT 1 FROM current_flags f WHERE f.scan_id = s.id AND f.flag = 'bad_scan')"]
        args: list[Any] = []
        if not include_unsure:
            where.append("NOT EXISTS (SELECT 1 FROM current_flags f WHERE f.scan_id = s.id AND f.flag = 'unsure')")
        if config_hash is not None:
            where.append(
                "NOT EXISTS (SELECT 1 FROM stage_status st WHERE st.scan_id = s.id AND st.config_hash = ? AND st.ok = 0)"
            )
            args.append(config_hash)
        with self._db.read() as db:
            rows = db.execute(
                f"""SELECT s.id, s.sha256, s.path, s.fastener_id, l.angle_deg, l.direction
                    FROM scans s JOIN current_labels l ON l.scan_id = s.id
                    WHERE {" AND ".join(where)} ORDER BY s.id""",
                args,
            ).fetchall()
        return [TrainingRow(*r) for r in rows]

    @staticmethod
    def training_set_id(rows: Iterable[TrainingRow]) -> str:
        """16 hex digits over the sorted (content hash, angle, direction) of a training set."""
        lines = sorted(f"{r.sha256}:{r.angle_deg}:{r.direction}" for r in rows)
        return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:16]

    def training_arrays(self, config_hash: str, cache: FeatureCache, *, include_unsure: bool = True) -> TrainingArrays:
        """``training_set(config_hash)`` joined with the cached features of that config.

        Scans whose pipeline failed or whose features are not cached yet are excluded and listed
        in ``excluded``, never zero-filled.
        """
        rows = self.training_set(config_hash, include_unsure=include_unsure)
        m = cache.load_matrix([r.sha256 for r in rows], config_hash)
        by_sha = {r.sha256: r for r in rows}
        kept = [by_sha[s] for s in m.sha256]
        excluded = {by_sha[s].scan_id: f"pipeline failed: {why}" for s, why in m.failed.items()}
        excluded.update({by_sha[s].scan_id: "features not computed" for s in m.missing})
        return TrainingArrays(
            X=m.X,
            y=np.array([r.angle_deg for r in kept], dtype=np.float64),
            groups=np.array([r.fastener_id or f"scan{r.scan_id}" for r in kept], dtype=str),
            directions=np.array([r.direction for r in kept], dtype=str),
            scan_ids=np.array([r.scan_id for r in kept], dtype=np.int64),
            training_set_id=self.training_set_id(kept),
            excluded=dict(sorted(excluded.items())),
        )

    def export_labels_csv(
        self,
        path: str | Path,
        features_lookup: FeaturesLookup | None = None,
        *,
        include_unlabelled: bool = False,
    ) -> int:
        """Write the current labels as CSV, atomically (temporary file, then ``os.replace``).

        Columns: ``scan_id, sha256, path, fastener_id, fastener_type, units, angle_deg, state,
        direction, annotator, labelled_at, config_hash, model_version, suggestion_deg,
        suggestion_std_deg, blind, note, flags`` (``;``-separated), ``flag_reasons``, then, with
        ``features_lookup``, ``f0 .. f{p-1}`` (float32, 9 significant digits: exact round trip;
        empty cells for scans without features, never zeros).

        Args:
            path: The CSV file.
            features_lookup: sha256 -> vector (callable or mapping), e.g. ``cache.lookup(cfg_hash)``.
            include_unlabelled: Also write scans without a label (label columns empty).

        Returns:
            Rows written (without the header).

        Raises:
            StoreError: Feature vectors of different lengths, or the file cannot be written.
        """
        rows = self.list_scans(ScanFilter(labelled=None if include_unlabelled else True))
        with self._db.read() as db:
            reasons: dict[int, list[str]] = {}
            for scan_id, flag, reason in db.execute(
                "SELECT scan_id, flag, reason FROM current_flags WHERE reason IS NOT NULL ORDER BY scan_id, flag"
            ):
                reasons.setdefault(scan_id, []).append(f"{flag}: {reason}")
        lookup: Callable[[str], Any] | None = None
        if features_lookup is not None:
            lookup = features_lookup.get if isinstance(features_lookup, Mapping) else features_lookup
        vectors: list[np.ndarray | None] = []
        p = None
        for r in rows:
            v = None if lookup is None else lookup(r.scan.sha256)
            if v is not None:
                v = np.asarray(v, dtype=np.float32).ravel()
                if p is not None and v.size != p:
                    raise StoreError(f"{path}: feature vectors of different lengths ({p} and {v.size})")
                p = v.size
            vectors.append(v)
        header = list(_CSV_COLUMNS) + [f"f{i}" for i in range(p or 0)]
        dest = Path(path)
        try:
            with atomic_write(dest, "w", mkdir=False) as fh:
                w = csv.writer(fh)
                w.writerow(header)
                for r, v in zip(rows, vectors):
                    s, lab = r.scan, r.label
                    label_cells: list[Any] = [""] * 11
                    if lab is not None:
                        label_cells = [
                            lab.angle_deg, lab.state, lab.direction, lab.annotator, lab.created_at, lab.config_hash,
                            "" if lab.model_version is None else lab.model_version,
                            "" if lab.suggestion_deg is None else repr(lab.suggestion_deg),
                            "" if lab.suggestion_std_deg is None else repr(lab.suggestion_std_deg),
                            int(lab.blind), lab.note or "",
                        ]  # fmt: skip
                    cells = [s.id, s.sha256, s.path, s.fastener_id or "", s.fastener_type or "", s.units or "",
                             *label_cells, ";".join(r.flags), "; ".join(reasons.get(s.id, []))]  # fmt: skip
                    if p:
                        cells += [f"{x:.9g}" for x in v.tolist()] if v is not None else [""] * p
                    w.writerow(cells)
        except OSError as err:
            raise StoreError(f"{dest}: cannot write labels CSV ({err.strerror or err})") from err
        return len(rows)

    def import_labels_csv(
        self,
        path: str | Path,
        *,
        annotator: str | None = None,
        config_hash: str = "imported",
        source: str | None = None,
    ) -> ImportReport:
        """Read a labels CSV (``export_labels_csv``'s format, or a manifest) in one transaction.

        Required columns: ``sha256, path``; a row with ``angle_deg`` and ``direction`` also labels
        the scan unless that is already its current label. Optional: ``fastener_id,
        fastener_type, units, annotator, config_hash, note``. Flags and feature columns are ignored.

        Args:
            path: The CSV file.
            annotator: Overrides the file's ``annotator`` column (required when it has none).
            config_hash: For rows without a ``config_hash`` cell.
            source: Import batch name for new scans (default: the file name).

        Raises:
            StoreError: ``file:line: problem``; nothing is written then.
        """
        path = Path(path)
        try:
            with open(path, newline="", encoding="utf-8") as fh:
                records = list(csv.DictReader(fh))
        except (OSError, UnicodeDecodeError, csv.Error) as err:
            raise StoreError(f"{path}: cannot read labels CSV ({err})") from err
        if records and not {"sha256", "path"} <= set(records[0]):
            raise StoreError(f"{path}: needs columns sha256 and path")
        source = source or path.name
        scans_added = labels_added = unchanged = 0
        with self._db.transaction():
            for line, rec in enumerate(records, start=2):
                try:
                    before = self.scan_by_sha256(rec["sha256"])
                    scan_id = self.add_scan(
                        rec["path"], _sha(rec["sha256"]), fastener_id=rec.get("fastener_id") or None,
                        fastener_type=rec.get("fastener_type") or None, units=rec.get("units") or None, source=source,
                    )  # fmt: skip
                    scans_added += before is None
                    if not rec.get("angle_deg"):
                        continue
                    angle = _angle(int(rec["angle_deg"]))
                    direction = _direction(rec.get("direction"))
                    current = self.current_label(scan_id)
                    if current is not None and (current.angle_deg, current.direction) == (angle, direction):
                        unchanged += 1
                        continue
                    who = annotator or rec.get("annotator") or ""
                    self.add_label(scan_id, angle, direction, _name(who, "annotator"),
                                   rec.get("config_hash") or config_hash, note=rec.get("note") or None)  # fmt: skip
                    labels_added += 1
                except (ValueError, KeyError) as err:
                    raise StoreError(f"{path}:{line}: {err}") from err
        return ImportReport(scans_added, labels_added, unchanged)


__all__ = ["DB_FILE", "ImportReport", "LabelStore", "SyncReport", "TrainingArrays"]
