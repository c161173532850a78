"""What a batch runs over: scans with their fastener identity, position and inspection.

Sources (``read_items``):

- a **manifest** (a ``.csv`` file): one row per scan. Columns: ``scan`` (or ``path``; relative
  to the manifest's folder), and optionally ``inspection`` (id), ``inspected_at`` (ISO 8601),
  ``scanned_at``, the position ``line``, ``track``, ``km`` (kilometre point), ``sleeper``,
  ``side``, ``position``, ``fastener_id`` (an explicit identity; else the position is the
  identity), ``reference`` (1: the fastener's reference scan, of known state
  ``reference_angle_deg``) and ``units``. Other columns are
  kept as scan metadata. A bad row is a one-line error naming the file and line, before any
  work.
- a **folder**: every scan file in it (recursively); the fastener is named by the file
  (``f03_...`` -> ``f03``, else the path relative to the folder without its suffix).
- a **scan file**: as a folder of one.

A fastener with neither an id nor a known position is named by its file, so every scan has an
identity; the same identity in two inspections is the same fastener.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cpd_viewer.errors import CpdError, StoreError
from cpd_viewer.store.line import LinePosition, positions_from_mapping

if TYPE_CHECKING:
    from cpd_viewer.store import LabelStore

MANIFEST_KEYS: frozenset[str] = frozenset({
    "scan", "path", "inspection", "inspected_at", "scanned_at", "line", "track", "km", "sleeper", "side", "position",
    "fastener_id", "reference", "reference_angle_deg", "units",
})  # fmt: skip
"""Manifest columns the batch reads; the others become scan metadata."""

TRUE_WORDS = frozenset({"1", "true", "yes", "y", "reference", "ref"})
FALSE_WORDS = frozenset({"", "0", "false", "no", "n"})


class BatchInputError(CpdError):
    """A manifest, folder or option the batch cannot use (one line naming the file)."""


@dataclass(frozen=True)
class LineItem:
    """One scan for the batch."""

    path: str
    """The scan file (absolute)."""
    fastener_key: str
    """The fastener's identity (``fastener_id``, else ``LinePosition.key()``, else the file)."""
    position: LinePosition = field(default_factory=LinePosition)
    inspection: str | None = None
    """Inspection id (None: results only, no inspection)."""
    inspected_at: str | None = None
    scanned_at: str | None = None
    reference: bool = False
    """The fastener's reference scan (``LabelStore.set_reference``)."""
    reference_angle_deg: float | None = None
    """The reference scan's known bolt angle (degrees): what relative estimates add the change to."""
    units: str = "auto"
    meta: dict[str, Any] = field(default_factory=dict, compare=False)
    """Other manifest columns (synthetic truth ...), kept with the scan."""
    source: str = ""
    """Where it was listed: ``manifest.csv:12``, a folder, or a file."""


def _value(v: str) -> Any:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return int(f) if f.is_integer() and v.strip().lstrip("-").isdigit() else f


def _flag(v: str | None, where: str) -> bool:
    w = (v or "").strip().lower()
    if w in TRUE_WORDS:
        return True
    if w in FALSE_WORDS:
        return False
    raise BatchInputError(f"{where}: reference must be 1/0 (true/false), got {v!r}")


def read_manifest(
    path: str | os.PathLike[str], *, inspection: str | None = None, inspected_at: str | None = None, units: str = "auto"
) -> list[LineItem]:
    """The items a manifest lists (see the module docstring).

    Args:
        path: The CSV file.
        inspection: Inspection id for rows without an ``inspection`` column value (and the id of
            every row when the manifest has no such column).
        inspected_at: Time for rows without one.
        units: Scan units for rows without a ``units`` value.

    Raises:
        BatchInputError: Unreadable file, no ``scan``/``path`` column, or a bad row (one line
            naming ``file:line`` and the problem).
    """
    from cpd_viewer.store import read_csv_rows

    mpath = Path(path)
    try:
        rows = read_csv_rows(mpath, what="manifest")
    except StoreError as err:
        raise BatchInputError(str(err)) from err
    if not rows:
        raise BatchInputError(f"{mpath}: the manifest lists no scans")
    if not ({"scan", "path"} & set(rows[0])):
        raise BatchInputError(f"{mpath}: a manifest needs a 'scan' (or 'path') column")
    out = []
    for line, row in enumerate(rows, start=2):
        where = f"{mpath}:{line}"
        rel = (row.get("scan") or row.get("path") or "").strip()
        if not rel:
            raise BatchInputError(f"{where}: no scan file named")
        f = Path(rel) if Path(rel).is_absolute() else mpath.parent / rel
        try:
            pos = positions_from_mapping(row)
        except ValueError as err:
            raise BatchInputError(f"{where}: {err}") from None
        ref = _flag(row.get("reference"), where)
        ref_angle = None
        if ref:
            txt = (row.get("reference_angle_deg") or "").strip()
            try:
                ref_angle = float(txt)
            except ValueError:
                raise BatchInputError(
                    f"{where}: a reference scan needs its known state: reference_angle_deg "
                    f"(degrees, 0-270), got {txt!r}"
                ) from None
            if not 0.0 <= ref_angle <= 360.0:
                raise BatchInputError(f"{where}: reference_angle_deg must be in 0..360 degrees, got {txt!r}")
        fid = (row.get("fastener_id") or "").strip()
        key = fid or (pos.key() if pos.known else _file_key(f, mpath.parent))
        meta = {k: _value(v) for k, v in row.items() if k not in MANIFEST_KEYS and v not in (None, "")}
        out.append(LineItem(
            path=str(f.resolve()), fastener_key=key, position=pos,
            inspection=(row.get("inspection") or "").strip() or inspection,
            inspected_at=(row.get("inspected_at") or "").strip() or inspected_at,
            scanned_at=(row.get("scanned_at") or "").strip() or None,
            reference=ref, reference_angle_deg=ref_angle, units=(row.get("units") or "").strip() or units,
            meta=meta, source=where,
        ))  # fmt: skip
    return out


def is_manifest(path: Path) -> bool:
    """True for a ``.csv`` file whose header names a ``scan`` or ``path`` column (a CSV point
    cloud has x, y, z columns instead)."""
    if not (path.is_file() and path.suffix.lower() == ".csv"):
        return False
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            head = f.readline()
    except OSError:
        return False
    cols = {c.strip().strip('"').lower() for c in head.split(",")}
    return bool({"scan", "path"} & cols)


def _file_key(path: Path, base: Path) -> str:
    from cpd_viewer.workspace.importing import guess_fastener

    g = guess_fastener(path)
    if g:
        return g
    try:
        rel = path.resolve().relative_to(base.resolve())
    except ValueError:
        rel = Path(path.name)
    return rel.with_suffix("").as_posix()


def read_items(
    paths: Iterable[str | os.PathLike[str]],
    *,
    inspection: str | None = None,
    inspected_at: str | None = None,
    units: str = "auto",
) -> list[LineItem]:
    """Items from manifests (``.csv``), folders and scan files, in the order given.

    A scan listed twice for the same inspection and fastener is kept once (the last listing).

    Raises:
        BatchInputError: A path that does not exist, a folder without scans, or a bad manifest.
    """
    from cpd_viewer.io import SCAN_SUFFIXES

    out: list[LineItem] = []
    for p in map(Path, paths):
        if is_manifest(p):
            out += read_manifest(p, inspection=inspection, inspected_at=inspected_at, units=units)
        elif p.is_dir():
            files = sorted(
                q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in SCAN_SUFFIXES and not is_manifest(q)
            )
            if not files:
                raise BatchInputError(f"{p}: no scan files ({' '.join(SCAN_SUFFIXES)})")
            out += [
                LineItem(
                    str(q.resolve()),
                    _file_key(q, p),
                    inspection=inspection,
                    inspected_at=inspected_at,
                    units=units,
                    source=str(p),
                )
                for q in files
            ]
        elif p.is_file():
            out.append(
                LineItem(
                    str(p.resolve()),
                    _file_key(p, p.parent),
                    inspection=inspection,
                    inspected_at=inspected_at,
                    units=units,
                    source=str(p),
                )
            )
        else:
            raise BatchInputError(f"{p}: no such file or directory")
    seen: dict[tuple[str | None, str], int] = {}
    for i, it in enumerate(out):
        seen[(it.inspection, it.fastener_key)] = i
    return [out[i] for i in sorted(seen.values())]


def workspace_items(store: LabelStore, inspection: str | None = None) -> list[LineItem]:
    """Items of scans already in the store: the scans of every recorded inspection (or of the
    one named), else (no inspection recorded) every scan of the workspace without an inspection.

    Raises:
        BatchInputError: ``inspection`` is not recorded.
    """
    ins = [i for i in store.list_inspections() if inspection is None or i.id == inspection]
    if inspection is not None and not ins:
        known = ", ".join(i.id for i in store.list_inspections()) or "none"
        raise BatchInputError(f"{store.path}: no inspection {inspection!r} (recorded: {known})")
    out = []
    for i in ins:
        for r in store.inspection_rows(i.id):
            scan = store.get_scan(r.scan_id)
            out.append(
                LineItem(
                    str(store.resolve(r.scan_path)),
                    r.fastener.key,
                    r.fastener.position,
                    i.id,
                    i.inspected_at,
                    r.scanned_at,
                    units=(scan.units if scan is not None else None) or "auto",
                    meta=dict(scan.meta) if scan else {},
                    source=f"inspection {i.id}",
                )
            )
    if ins:
        return out
    for row in store.list_scans("all"):
        s = row.scan
        out.append(
            LineItem(
                str(store.resolve(s.path)),
                s.fastener_id or Path(s.path).stem,
                units=s.units or "auto",
                meta=dict(s.meta),
                source="workspace",
            )
        )
    return out


__all__ = [
    "MANIFEST_KEYS",
    "BatchInputError",
    "LineItem",
    "is_manifest",
    "read_items",
    "read_manifest",
    "workspace_items",
]
