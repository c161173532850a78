"""Bringing scans into a workspace: files and folders, browser uploads, manifests with labels.

The functions take what they need: the ``LabelStore`` (whose directory is the workspace root;
relative scan paths are relative to it), the fastener type to record (the template's name), and
the files. Every file is loaded once (``cpd_viewer.io.load_scan``) before it is registered, so a
scan in the store is always readable; a file that is not is reported in ``ImportResult.errors``
and skipped. Copies into ``scans/`` go through ``cpd_viewer.atomic``.

Uploaded names never leave ``scans/``: :func:`safe_upload_name` keeps only the last component of
the name (either slash), refuses NUL bytes, empty names and suffixes ``load_scan`` does not read,
replaces other characters and cuts long names; an existing symlink or non-file in ``scans/``
is never written through.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cpd_viewer.atomic import atomic_path, write_bytes
from cpd_viewer.errors import CpdError, StoreError
from cpd_viewer.io import SCAN_SUFFIXES
from cpd_viewer.store import parse_direction, read_csv_rows, row_label, sha256_file

from .settings import IMPORTED_CONFIG, SYNTHETIC_ANNOTATOR, WorkspaceError

if TYPE_CHECKING:
    from cpd_viewer.store import LabelStore

UPLOAD_NAME_CHARS = 120
"""Uploaded file names are cut to this many characters before the suffix."""

FastenerType = str | Callable[[], str | None] | None
"""The fastener type recorded on new scans, or a function giving it (called only when a scan is new)."""


@dataclass
class ImportResult:
    """What an import did."""

    added: list[int] = field(default_factory=list)
    """New scan ids."""
    existing: list[int] = field(default_factory=list)
    """Scans already in the workspace (same content)."""
    labelled: int = 0
    """Labels written (manifest imports)."""
    errors: list[str] = field(default_factory=list)
    """One line per file that could not be imported."""

    def summary(self) -> str:
        """``"3 scans added, 1 already present, 2 labels, 1 failed"``."""
        s = f"{len(self.added)} scans added, {len(self.existing)} already present"
        if self.labelled:
            s += f", {self.labelled} labels"
        if self.errors:
            s += f", {len(self.errors)} failed"
        return s


def guess_fastener(path: Path) -> str | None:
    """A fastener id from a file name like ``f03_...`` or ``fastener-12_...`` (else None)."""
    m = re.match(r"^((?:f|fastener)[-_]?\d+)", path.stem, re.IGNORECASE)
    return m.group(1) if m else None


def _num(v: str) -> Any:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return int(f) if f.is_integer() and re.fullmatch(r"-?\d+", v.strip()) else f


def _shown(name: str) -> str:
    return repr(name if len(name) <= 80 else name[:60] + "..." + name[-12:])


def safe_upload_name(filename: str) -> str:
    """The name an uploaded scan is stored under: one component, inside ``scans/``.

    ``"../../x.ply"``, ``"/etc/x.ply"`` and ``"..\\\\x.ply"`` become ``"x.ply"``; characters
    other than letters, digits, ``.``, ``_`` and ``-`` become ``_``; leading dots go (no hidden
    files); the stem is cut to ``UPLOAD_NAME_CHARS``.

    Raises:
        WorkspaceError: A NUL byte, no name at all, or a suffix ``load_scan`` does not read
            (one line quoting the name).
    """
    if not isinstance(filename, str):
        raise WorkspaceError(f"upload: the file name must be text, got {type(filename).__name__}")
    if "\x00" in filename:
        raise WorkspaceError(f"upload {_shown(filename)}: the file name contains a NUL byte")
    base = re.split(r"[\\/]", filename)[-1].strip()
    if base in ("", ".", ".."):
        raise WorkspaceError(f"upload {_shown(filename)}: no file name")
    suffix = Path(base).suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise WorkspaceError(f"upload {_shown(filename)}: not a scan file (expected {' '.join(SCAN_SUFFIXES)})")
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", base[: -len(suffix)]).strip("._-") or "upload"
    return stem[:UPLOAD_NAME_CHARS] + suffix


def copy_in(root: Path, src: Path, sha: str) -> str:
    """Copy a scan file into ``root/scans/`` and return its path relative to ``root``.

    The file keeps its name unless that name holds other content, a symlink or a directory;
    then ``<stem>-<sha[:8]><suffix>`` (and longer hash prefixes) are tried. A file of the same
    content already there is reused.
    """
    scans = root / "scans"
    scans.mkdir(exist_ok=True)
    names = [src.name] + [f"{src.stem}-{sha[:n]}{src.suffix}" for n in (8, 16, 64)]
    for name in names:
        dest = scans / name
        if dest.is_symlink() or (os.path.lexists(dest) and not dest.is_file()):
            continue
        if dest.is_file():
            if sha256_file(dest) == sha:
                return str(dest.relative_to(root))
            continue
        with atomic_path(dest, mkdir=False) as tmp:
            shutil.copyfile(src, tmp)
        return str(dest.relative_to(root))
    raise WorkspaceError(f"{scans}: no free name for {src.name}")


def detected_units(scale_to_mm: float) -> str | None:
    """The unit name (``io.UNITS``) that ``units='auto'`` chose for a file, from its scale to mm."""
    from cpd_viewer.io import UNITS

    return next((name for name, f in UNITS.items() if abs(f - scale_to_mm) < 1e-12), None)


def register_file(
    store: LabelStore,
    path: Path,
    *,
    copy: bool,
    fastener_type: FastenerType = None,
    units: str = "auto",
    fastener_id: str | None = None,
    source: str | None = None,
    meta: dict[str, Any] | None = None,
) -> tuple[int, bool]:
    """Validate (load), copy and register one file.

    Returns:
        ``(scan id, newly added)``; a file whose content is already there is not read again.

    Raises:
        ScanLoadError: The file cannot be read as a scan (one line).
        StoreError: It cannot be hashed or registered.
    """
    from cpd_viewer.io import load_scan

    root = store.path.parent.resolve()
    sha = sha256_file(path)
    found = store.scan_by_sha256(sha)
    if found is not None:
        return found.id, False
    scan = load_scan(path, units=units)  # raises ScanLoadError with one line
    resolved = path.resolve()
    if copy and not resolved.is_relative_to(root / "scans"):
        rel = copy_in(root, path, sha)
    elif resolved.is_relative_to(root):
        rel = str(resolved.relative_to(root))  # already inside: keep it relative
    else:
        rel = str(resolved)
    ftype = fastener_type() if callable(fastener_type) else fastener_type
    sid = store.add_scan(
        rel, sha, fastener_id=fastener_id or guess_fastener(path), fastener_type=ftype,
        units=units if units != "auto" else detected_units(scan.scale_to_mm), n_points=scan.n_points, source=source,
        meta=meta or {},
    )  # fmt: skip
    return sid, True


def import_paths(
    store: LabelStore,
    paths: Iterable[str | os.PathLike[str]],
    *,
    fastener_type: FastenerType = None,
    copy: bool = True,
    units: str = "auto",
    source: str | None = None,
) -> ImportResult:
    """Import scan files and folders (recursively, every file ``load_scan`` reads: ``SCAN_SUFFIXES``).

    A file that cannot be read is reported in ``errors`` and skipped; the rest go in.
    """
    res = ImportResult()
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(
                q
                for q in p.rglob("*")
                if q.is_file() and q.suffix.lower() in SCAN_SUFFIXES and q.name != "manifest.csv"
            )
        elif p.exists():
            files.append(p)
        else:
            res.errors.append(f"{p}: no such file or directory")
    source = source or f"import {time.strftime('%Y-%m-%d %H:%M')}"
    for f in files:
        try:
            sid, new = register_file(store, f, copy=copy, units=units, source=source, fastener_type=fastener_type)
        except (CpdError, OSError) as err:
            res.errors.append(str(err) if isinstance(err, CpdError) else f"{f}: {err}")
            continue
        (res.added if new else res.existing).append(sid)
    return res


def import_upload(
    store: LabelStore,
    filename: str,
    content: bytes,
    *,
    fastener_type: FastenerType = None,
    max_bytes: int | None = None,
) -> ImportResult:
    """Import one file uploaded through the browser (checked, then copied into ``scans/``).

    Args:
        store: The workspace's store.
        filename: The name the browser sent (untrusted: ``safe_upload_name``).
        content: The file's bytes.
        fastener_type: Recorded on a new scan.
        max_bytes: Refuse larger uploads (None: no limit).

    Returns:
        As ``import_paths``; its errors name the uploaded file, never the server's temporary path.

    Raises:
        WorkspaceError: A name that is not a scan file name, or over ``max_bytes`` (one line).
    """
    name = safe_upload_name(filename)
    if max_bytes is not None and len(content) > max_bytes:
        raise WorkspaceError(
            f"upload {name}: {len(content):,} bytes is more than the limit of {int(max_bytes):,} bytes"
        )
    root = store.path.parent
    with tempfile.TemporaryDirectory(dir=root, prefix=".upload-") as tmpd:
        tmp = Path(tmpd) / name
        write_bytes(tmp, content)
        res = import_paths(store, [tmp], copy=True, source=f"upload {name}", fastener_type=fastener_type)
    res.errors = [e.replace(str(tmp), name).replace(str(tmp.resolve()), name) for e in res.errors]
    return res


def import_manifest(
    store: LabelStore,
    manifest: str | os.PathLike[str],
    *,
    fastener_type: FastenerType = None,
    copy: bool = True,
    label: bool | Callable[[dict[str, str]], bool] = True,
    annotator: str = SYNTHETIC_ANNOTATOR,
    known_types: tuple[str, ...] | None = None,
) -> ImportResult:
    """Import the scans a manifest CSV lists, with their labels (the synth manifest format).

    Columns: ``scan`` (or ``path``; relative to the manifest's folder), ``fastener_id``,
    ``fastener_type`` (the scan's type; empty: ``fastener_type``), ``angle_deg``, ``direction``
    (the spellings of ``cpd_viewer.store.labels_csv``; tighten when missing); the other columns
    (``state``, ``repeat``, truth such as bolt travel, arch gap, pose) are kept as scan metadata.
    A row whose file, type or label is bad is reported in ``errors``; the others go in.

    Args:
        store: The workspace's store.
        manifest: The CSV file.
        fastener_type: Recorded on new scans whose row names no type.
        known_types: The types the workspace has templates for (a row of another type is an
            error); None: any.
        copy: Copy the files into ``scans/`` (else the store keeps their paths).
        label: Write labels from ``angle_deg``/``direction``: True, False, or a per-row predicate
            (the demo labels some fasteners and leaves the others for the annotator).
        annotator: Recorded on those labels.

    Raises:
        WorkspaceError: The manifest cannot be read or has no ``scan``/``path`` column.
    """
    mpath = Path(manifest)
    try:
        rows = read_csv_rows(mpath, what="manifest")
    except StoreError as err:
        raise WorkspaceError(str(err)) from err
    if rows and not ({"scan", "path"} & set(rows[0])):
        raise WorkspaceError(f"{mpath}: a manifest needs a 'scan' (or 'path') column")
    res = ImportResult()
    source = f"manifest {mpath.name}"
    for line, row in enumerate(rows, start=2):
        rel = row.get("scan") or row.get("path") or ""
        f = Path(rel) if Path(rel).is_absolute() else mpath.parent / rel
        row_type = (row.get("fastener_type") or "").strip() or None
        if row_type is not None and known_types is not None and row_type not in known_types:
            res.errors.append(
                f"{mpath}:{line}: fastener type {row_type!r} has no template in this workspace (known: "
                f"{', '.join(known_types)}); add one with `cpd-viewer init WORKSPACE --template "
                f"{row_type}=DIR`"
            )
            continue
        meta = {
            k: _num(v) for k, v in row.items() if k not in ("scan", "path", "fastener_type") and v not in (None, "")
        }
        if "angle_deg" in meta:
            meta.setdefault("true_angle_deg", meta["angle_deg"])
        if row.get("direction"):
            with contextlib.suppress(ValueError):  # the label below reports it
                meta["true_direction"] = parse_direction(row["direction"])
        try:
            sid, new = register_file(store, f, copy=copy, fastener_id=row.get("fastener_id") or None, source=source,
                                     meta=meta, fastener_type=row_type or fastener_type)  # fmt: skip
        except (CpdError, OSError) as err:
            res.errors.append(f"{mpath}:{line}: {err}")
            continue
        (res.added if new else res.existing).append(sid)
        if not (label(row) if callable(label) else label):
            continue
        try:
            state = row_label(row, default_direction="tighten")
        except ValueError as err:
            res.errors.append(f"{mpath}:{line}: {err}")
            continue
        if state is None:
            continue
        cur = store.current_label(sid)
        if cur is None or (cur.angle_deg, cur.direction) != state:
            store.add_label(sid, *state, annotator, IMPORTED_CONFIG, note=f"from {mpath.name}")
            res.labelled += 1
    return res


__all__ = [
    "UPLOAD_NAME_CHARS", "ImportResult", "copy_in", "guess_fastener", "import_manifest", "import_paths",
    "import_upload", "register_file", "safe_upload_name",
]  # fmt: skip
