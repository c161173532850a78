"""``LabelStore`` part: labels as CSV, out and in, and the one CSV label reader of cpd_viewer.

The reader (:func:`read_csv_rows`, :func:`row_label`, :func:`parse_direction`,
:func:`parse_angle`) is shared by :meth:`LabelsCsvMixin.import_labels_csv` (a labels CSV of an
export: scans by content hash) and ``Workspace.import_manifest`` (a scan manifest such as the
synthetic scanner's: scan files to copy in), so both accept the same spellings:

- ``angle_deg``: one of 0, 45, ..., 270 (``90`` or ``90.0``); anything else is an error, never
  rounded to a state (the truth of a synthetic scan goes in ``true_angle_deg``).
- ``direction``: ``tighten`` / ``tightening`` / ``t`` / ``+`` / ``up`` or ``loosen`` /
  ``loosening`` / ``l`` / ``-`` / ``down``, any case.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.atomic import atomic_write
from cpd_viewer.errors import StoreError

from ._base import check_name, check_sha
from .events import EventsMixin
from .records import ScanFilter
from .scans import ScansMixin
from .schema import ANGLES_DEG

FeaturesLookup = Callable[[str], npt.ArrayLike | None] | Mapping[str, npt.ArrayLike]
"""sha256 -> feature vector (or None when the scan has none)."""

CSV_COLUMNS = (
    "scan_id", "sha256", "path", "fastener_id", "fastener_type", "units", "angle_deg", "state", "direction",
    "annotator", "labelled_at", "config_hash", "model_version", "suggestion_deg", "suggestion_std_deg", "blind",
    "note", "flags", "flag_reasons",
)  # fmt: skip
"""The columns of ``export_labels_csv`` (then ``f0 .. f{p-1}`` with features)."""

_TIGHTEN = ("tighten", "tightening", "t", "+", "up")
_LOOSEN = ("loosen", "loosening", "l", "-", "down")


def parse_direction(value: Any) -> str:
    """``'tighten'`` or ``'loosen'`` from a CSV cell (the spellings in the module docstring).

    Raises:
        ValueError: Anything else.
    """
    s = str(value if value is not None else "").strip().lower()
    if s in _TIGHTEN:
        return "tighten"
    if s in _LOOSEN:
        return "loosen"
    raise ValueError(f"direction must be tighten or loosen, got {value!r}")


def parse_angle(value: Any) -> int:
    """A state's angle (degrees) from a CSV cell: ``"90"`` or ``"90.0"``.

    Raises:
        ValueError: Not a number, or not one of ``ANGLES_DEG``.
    """
    try:
        x = float(str(value).strip())
    except (TypeError, ValueError):
        raise ValueError(f"angle_deg must be one of {ANGLES_DEG}, got {value!r}") from None
    if not math.isfinite(x) or x not in ANGLES_DEG:
        raise ValueError(f"angle_deg must be one of {ANGLES_DEG}, got {value!r}")
    return int(x)


def row_label(row: Mapping[str, Any], *, default_direction: str | None = None) -> tuple[int, str] | None:
    """The ``(angle_deg, direction)`` a CSV row labels its scan with, or None without an angle.

    Args:
        row: One ``csv.DictReader`` row.
        default_direction: For rows with an angle but no direction cell (manifests); None makes
            the direction required.

    Raises:
        ValueError: A bad angle or direction (one line, for ``file:line: ...``).
    """
    cell = row.get("angle_deg")
    if cell is None or str(cell).strip() == "":
        return None
    angle = parse_angle(cell)
    d = row.get("direction")
    if (d is None or str(d).strip() == "") and default_direction is not None:
        return angle, parse_direction(default_direction)
    return angle, parse_direction(d)


def read_csv_rows(path: str | Path, *, what: str = "labels CSV") -> list[dict[str, str]]:
    """Every row of a CSV file with a header line, as dicts (line ``i`` of the file is row ``i - 2``).

    Raises:
        StoreError: The file cannot be read or is not CSV (one line naming it).
    """
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            return list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise StoreError(f"{path}: cannot read {what} ({err})") from err


@dataclass(frozen=True)
class ImportReport:
    """What ``import_labels_csv`` did."""

    scans_added: int
    labels_added: int
    unchanged: int
    """Rows whose scan already had that label."""


class LabelsCsvMixin(ScansMixin, EventsMixin):
    """``export_labels_csv`` and ``import_labels_csv``."""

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
        header = list(CSV_COLUMNS) + [f"f{i}" for i in range(p or 0)]
        dest = Path(path)
        try:
            with atomic_write(dest, "w", mkdir=False) as fh:
                w = csv.writer(fh)
                w.writerow(header)
                for r, v in zip(rows, vectors, strict=True):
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

        Required columns: ``sha256, path``; a row with ``angle_deg`` (and ``direction``) also
        labels the scan unless that is already its current label (spellings: the module
        docstring). Optional: ``fastener_id, fastener_type, units, annotator, config_hash,
        note``. Flags and feature columns are ignored.

        Args:
            path: The CSV file.
            annotator: Overrides the file's ``annotator`` column (required when it has none).
            config_hash: For rows without a ``config_hash`` cell.
            source: Import batch name for new scans (default: the file name).

        Returns:
            Scans and labels added, rows already current.

        Raises:
            StoreError: ``file:line: problem``; nothing is written then.
        """
        path = Path(path)
        records = read_csv_rows(path)
        if records and not {"sha256", "path"} <= set(records[0]):
            raise StoreError(f"{path}: needs columns sha256 and path")
        source = source or path.name
        scans_added = labels_added = unchanged = 0
        with self._db.transaction():
            for line, rec in enumerate(records, start=2):
                try:
                    before = self.scan_by_sha256(rec["sha256"])
                    scan_id = self.add_scan(
                        rec["path"], check_sha(rec["sha256"]), fastener_id=rec.get("fastener_id") or None,
                        fastener_type=rec.get("fastener_type") or None, units=rec.get("units") or None, source=source,
                    )  # fmt: skip
                    scans_added += before is None
                    label = row_label(rec)
                    if label is None:
                        continue
                    current = self.current_label(scan_id)
                    if current is not None and (current.angle_deg, current.direction) == label:
                        unchanged += 1
                        continue
                    who = annotator or rec.get("annotator") or ""
                    self.add_label(scan_id, *label, check_name(who, "annotator"),
                                   rec.get("config_hash") or config_hash, note=rec.get("note") or None)  # fmt: skip
                    labels_added += 1
                except (ValueError, KeyError) as err:
                    raise StoreError(f"{path}:{line}: {err}") from err
        return ImportReport(scans_added, labels_added, unchanged)


__all__ = [
    "CSV_COLUMNS", "FeaturesLookup", "ImportReport", "LabelsCsvMixin", "parse_angle", "parse_direction",
    "read_csv_rows", "row_label",
]  # fmt: skip
