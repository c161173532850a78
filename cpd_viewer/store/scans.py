"""``LabelStore`` part: scans (one row per content), the scan browser's query and the counts."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from ._base import (
    LABEL_FIELDS,
    SCAN_COLS,
    StoreBase,
    check_sha,
    inserted_id,
    label_of,
    prefixed,
    scan_of,
)
from ._sqlite import utc_now
from .features import dumps_json, sha256_file
from .records import Counts, Prediction, Scan, ScanFilter, ScanRow
from .schema import ANGLES_DEG, DIRECTIONS, FLAGS, STATE_HALF_WIDTH_DEG


class ScansMixin(StoreBase):
    """Scans, ``list_scans`` / ``scan_row`` / ``scan_ids`` (the browser) and ``counts``."""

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
                (path, check_sha(sha), s.get("fastener_id"), s.get("fastener_type"), s.get("units"),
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
                ids.append(inserted_id(cur))
        return ids

    def get_scan(self, scan_id: int) -> Scan | None:
        """The scan with this id, or None."""
        with self._db.read() as db:
            row = db.execute(f"SELECT {SCAN_COLS} FROM scans s WHERE s.id = ?", (int(scan_id),)).fetchone()
        return None if row is None else scan_of(row)

    def scan_by_sha256(self, sha256: str) -> Scan | None:
        """The scan with this content, or None."""
        with self._db.read() as db:
            row = db.execute(f"SELECT {SCAN_COLS} FROM scans s WHERE s.sha256 = ?", (sha256,)).fetchone()
        return None if row is None else scan_of(row)

    def resolve(self, path: str | Path | Scan) -> Path:
        """Absolute path of a scan file: relative paths are relative to the workspace directory."""
        p = Path(path.path if isinstance(path, Scan) else path)
        return p if p.is_absolute() else self.path.parent / p

    def _resolve_filter(self, db: sqlite3.Connection, f: ScanFilter | str) -> tuple[ScanFilter, int | None]:
        flt = ScanFilter.preset(f) if isinstance(f, str) else f
        mv = flt.model_version
        if mv is None:
            mv = self._active_version(db)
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
        if flt.predicted_state_deg is not None:  # as nearest_state_deg: clip, then (X - 22.5, X + 22.5]
            lo, hi = ANGLES_DEG[0], ANGLES_DEG[-1]
            where.append(
                f"p.angle_deg IS NOT NULL AND min(max(p.angle_deg, {lo}), {hi}) - ? > -{STATE_HALF_WIDTH_DEG}"
                f" AND min(max(p.angle_deg, {lo}), {hi}) - ? <= {STATE_HALF_WIDTH_DEG}"
            )
            args += [flt.predicted_state_deg, flt.predicted_state_deg]
        if flt.direction is not None:
            where.append("l.direction = ?")
            args.append(flt.direction)
        if flt.flagged is not None:
            where.append(
                ("" if flt.flagged else "NOT ") + "EXISTS (SELECT 1 FROM current_flags f WHERE f.scan_id = s.id)"
            )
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

    def list_scans(
        self, filter: ScanFilter | str = "all", *, limit: int | None = None, offset: int = 0
    ) -> list[ScanRow]:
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
            "(SELECT group_concat(flag, ',') FROM "
            "(SELECT flag FROM current_flags f WHERE f.scan_id = s.id ORDER BY flag))"
        )
        select = (
            f"{SCAN_COLS}, {prefixed('l', LABEL_FIELDS)}, p.angle_deg, p.std_deg, p.created_at, "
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
            label = None if r[10] is None else label_of(r[10:24])
            pred = None if r[24] is None or mv is None else Prediction(r[0], mv, r[24], r[25], r[26])
            flags = tuple(r[27].split(",")) if r[27] else ()
            out.append(ScanRow(scan_of(r[:10]), label, flags, pred, r[28], r[29]))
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
            per_flag.update(
                db.execute("SELECT flag, count(DISTINCT scan_id) FROM current_flags GROUP BY flag").fetchall()
            )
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


__all__ = ["ScansMixin"]
