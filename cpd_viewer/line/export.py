"""Batch and inspection results as CSV and Parquet tables (atomic writes).

One table shape for both: a row per scan (batch) or per fastener (inspection), the position
columns first. Parquet through pyarrow with an explicit schema (types do not depend on the
first row); CSV through the csv module. Every file is written to a temporary name and renamed
(``cpd_viewer.atomic``), so a killed export leaves the previous file or none.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from cpd_viewer.atomic import atomic_path, write_text

from .batch import BatchRow, state_of
from .status import FastenerStatus, shown_angle

COLUMNS: tuple[tuple[str, str], ...] = (
    ("inspection", "string"), ("inspected_at", "string"), ("fastener", "string"),
    ("line", "string"), ("track", "string"), ("km", "float64"), ("sleeper", "int64"), ("side", "string"),
    ("position", "string"), ("scan_id", "int64"), ("scan", "string"), ("sha256", "string"),
    ("status", "string"), ("failed_stage", "string"), ("message", "string"),
    ("model_version", "int64"), ("feature_key", "string"), ("angle_deg", "float64"), ("std_deg", "float64"),
    ("state", "int64"), ("flags", "string"), ("previous_state", "int64"), ("change_states", "int64"),
    ("change_deg", "float64"), ("alerts", "string"), ("action", "string"), ("reference_scan_id", "int64"),
    ("relative_angle_deg", "float64"), ("relative_std_deg", "float64"), ("relative_method", "string"),
    ("computed", "bool"),
)  # fmt: skip
"""(name, Arrow type) of every exported column, in order."""
COLUMN_NAMES: tuple[str, ...] = tuple(n for n, _ in COLUMNS)


def batch_records(rows: Iterable[BatchRow]) -> list[dict[str, Any]]:
    """Export records of a batch's rows (one per scan; no comparison with other inspections)."""
    out = []
    for r in rows:
        it, e = r.item, r.estimate
        good = e if e is not None and e.ok else None
        out.append({
            "inspection": it.inspection, "inspected_at": it.inspected_at, "fastener": it.fastener_key,
            **_position(it.position), "scan_id": r.scan_id, "scan": it.path, "sha256": r.sha256,
            "status": "ok" if good is not None else "failed", "failed_stage": r.failed_stage, "message": r.message,
            "model_version": None if e is None else e.model_version,
            "feature_key": None if e is None else e.feature_key,
            "angle_deg": None if good is None else good.angle_deg, "std_deg": None if good is None else good.std_deg,
            "state": None if good is None else state_of(shown_angle(good)),
            "flags": "; ".join(e.flags) if e is not None else None,
            "reference_scan_id": None if e is None else e.reference_scan_id,
            "relative_angle_deg": None if e is None else e.relative_angle_deg,
            "relative_std_deg": None if e is None else e.relative_std_deg,
            "relative_method": None if e is None else e.relative_method, "computed": r.computed,
        })  # fmt: skip
    return out


def status_records(statuses: Iterable[FastenerStatus], inspected_at: str | None = None) -> list[dict[str, Any]]:
    """Export records of an inspection's fasteners (with change, alerts and action)."""
    out = []
    for s in statuses:
        r, e = s.row, s.row.estimate
        good = e if e is not None and e.ok else None
        out.append({
            "inspection": r.inspection_id, "inspected_at": inspected_at, "fastener": r.fastener.key,
            **_position(r.fastener.position), "scan_id": r.scan_id, "scan": r.scan_path, "sha256": r.sha256,
            "status": "ok" if good is not None else ("failed" if e is not None else "pending"),
            "failed_stage": None if e is None else e.failed_stage, "message": None if e is None else e.message,
            "model_version": None if e is None else e.model_version,
            "feature_key": None if e is None else e.feature_key,
            "angle_deg": None if good is None else good.angle_deg, "std_deg": None if good is None else good.std_deg,
            "state": s.state,
            "flags": "; ".join(e.flags) if e is not None else None, "previous_state": s.previous_state,
            "change_states": s.change_states, "change_deg": s.change_deg, "alerts": "; ".join(s.alerts),
            "action": s.action, "reference_scan_id": r.fastener.reference_scan_id,
            "relative_angle_deg": None if e is None else e.relative_angle_deg,
            "relative_std_deg": None if e is None else e.relative_std_deg,
            "relative_method": None if e is None else e.relative_method,
        })  # fmt: skip
    return out


def _position(p: Any) -> dict[str, Any]:
    return {"line": p.line, "track": p.track, "km": p.km, "sleeper": p.sleeper, "side": p.side, "position": p.position}


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return f"{v:.6g}" if abs(v) < 1e6 else f"{v:.6f}"
    return str(v)


def csv_text(records: Sequence[Mapping[str, Any]], columns: Sequence[str] = COLUMN_NAMES) -> str:
    """The records as CSV text (a header, then a row each; empty cells for None)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for rec in records:
        w.writerow([_cell(rec.get(c)) for c in columns])
    return buf.getvalue()


def write_csv(
    path: str | os.PathLike[str], records: Sequence[Mapping[str, Any]], columns: Sequence[str] = COLUMN_NAMES
) -> Path:
    """Write the records as CSV (atomically); returns the path."""
    return write_text(path, csv_text(records, columns))


def write_parquet(path: str | os.PathLike[str], records: Sequence[Mapping[str, Any]]) -> Path:
    """Write the records as Parquet with the ``COLUMNS`` schema (atomically); returns the path."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"string": pa.string(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}
    schema = pa.schema([(n, types[t]) for n, t in COLUMNS])
    table = pa.Table.from_pydict({n: [rec.get(n) for rec in records] for n in COLUMN_NAMES}, schema=schema)
    dest = Path(path)
    with atomic_path(dest, suffix=".parquet") as tmp:
        pq.write_table(table, tmp)
    return dest


def write_tables(stem: str | os.PathLike[str], records: Sequence[Mapping[str, Any]]) -> list[Path]:
    """``stem.csv`` and ``stem.parquet``; returns both paths."""
    s = Path(stem)
    return [write_csv(s.with_name(s.name + ".csv"), records), write_parquet(s.with_name(s.name + ".parquet"), records)]


__all__ = [
    "COLUMNS",
    "COLUMN_NAMES",
    "batch_records",
    "csv_text",
    "status_records",
    "write_csv",
    "write_parquet",
    "write_tables",
]
