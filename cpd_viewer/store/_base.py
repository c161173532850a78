"""What every part of ``LabelStore`` shares: row converters, value checks and the base class.

``LabelStore`` (``labels.py``) is one public face over several parts, one module each:
``scans`` (scans, the browser's queries, counts), ``events`` (the append-only label and flag
histories), ``models`` (configs, the model registry, predictions), ``stage_status`` (the
per-config pipeline status and feature index mirrored from the feature cache), ``training``
(the training set joined with cached features) and ``labels_csv`` (CSV export and import). Each
part is a mixin over :class:`StoreBase`, which holds the ``Database`` and its path.
"""

from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cpd_viewer.errors import StoreError

from ._sqlite import Database
from .records import LabelEvent, ModelRecord, Scan
from .schema import ANGLES_DEG, DIRECTIONS

ACTIVE_MODEL_KEY = "active_model_version"
"""``settings`` key of the active model version."""

SCAN_COLS = "s.id, s.path, s.sha256, s.fastener_id, s.fastener_type, s.units, s.n_points, s.added_at, s.source, s.meta"
LABEL_FIELDS = (
    "id, scan_id, kind, angle_deg, direction, annotator, created_at, config_hash, model_version, "
    "suggestion_deg, suggestion_std_deg, blind, note, retracts"
)
FLAG_FIELDS = "id, scan_id, flag, clears, reason, annotator, created_at"
MODEL_FIELDS = "version, created_at, config_hash, trainer, n_labels, metrics, path, training_set_id, note"


def inserted_id(cur: sqlite3.Cursor) -> int:
    """The row id an ``INSERT`` just made (``lastrowid`` is None only after other statements)."""
    if cur.lastrowid is None:
        raise StoreError("an INSERT reported no row id")
    return int(cur.lastrowid)


def prefixed(alias: str, names: str) -> str:
    """``"a, b"`` -> ``"l.a, l.b"`` for ``alias="l"``."""
    return ", ".join(f"{alias}.{n.strip()}" for n in names.split(","))


def scan_of(row: Sequence[Any]) -> Scan:
    """A ``Scan`` from the ``SCAN_COLS`` columns."""
    sid, path, sha, fastener_id, fastener_type, units, n_points, added_at, source, meta = row[:10]
    return Scan(sid, path, sha, fastener_id, fastener_type, units, n_points, added_at, source, meta=json.loads(meta))


def label_of(row: Sequence[Any]) -> LabelEvent:
    """A ``LabelEvent`` from the ``LABEL_FIELDS`` columns."""
    r = list(row)
    r[11] = bool(r[11])
    return LabelEvent(*r)


def model_of(row: Sequence[Any]) -> ModelRecord:
    """A ``ModelRecord`` from the ``MODEL_FIELDS`` columns."""
    v, created, cfg, trainer, n, metrics, path, ts, note = row
    return ModelRecord(v, created, cfg, trainer, n, json.loads(metrics), path, ts, note)


def check_angle(value: Any) -> int:
    """One of ``ANGLES_DEG`` as an int (bools, strings and other angles are refused)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"angle_deg must be one of {ANGLES_DEG}, got {value!r}")
    if value not in ANGLES_DEG:
        raise ValueError(f"angle_deg must be one of {ANGLES_DEG}, got {value!r}")
    return int(value)


def check_direction(value: Any) -> str:
    """``'tighten'`` or ``'loosen'`` exactly (CSV spellings: ``labels_csv.parse_direction``)."""
    if value not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {value!r}")
    return str(value)


def check_name(value: Any, what: str) -> str:
    """A non-empty string."""
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    return value


def check_opt_float(value: Any, what: str, *, nonneg: bool = False) -> float | None:
    """None, or a finite float (``>= 0`` with ``nonneg``)."""
    if value is None:
        return None
    x = float(value)
    if not math.isfinite(x) or (nonneg and x < 0):
        raise ValueError(f"{what} must be finite{' and >= 0' if nonneg else ''}, got {value!r}")
    return x


def check_sha(value: Any) -> str:
    """64 lowercase hex digits."""
    if not (isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value)):
        raise ValueError(f"sha256 must be 64 lowercase hex digits, got {value!r}")
    return value


class StoreBase:
    """The database and its path; the parts of ``LabelStore`` build on it."""

    path: Path
    _db: Database

    def _require_scan(self, db: sqlite3.Connection, scan_id: int) -> None:
        if db.execute("SELECT 1 FROM scans WHERE id = ?", (int(scan_id),)).fetchone() is None:
            raise StoreError(f"{self.path}: no scan with id {scan_id}")

    @staticmethod
    def _active_version(db: sqlite3.Connection) -> int | None:
        row = db.execute("SELECT value FROM settings WHERE key = ?", (ACTIVE_MODEL_KEY,)).fetchone()
        return None if row is None else int(row[0])

    @staticmethod
    def _set_setting(db: sqlite3.Connection, key: str, value: str | None) -> None:
        if value is None:
            db.execute("DELETE FROM settings WHERE key = ?", (key,))
        else:
            db.execute(
                "INSERT INTO settings (key, value) VALUES (?, ?) "
                "ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                (key, value),
            )
