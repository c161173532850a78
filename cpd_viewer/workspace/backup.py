"""Workspace backup and restore: one tar archive, consistent while the app runs, restored atomically.

An archive (``.tar``, or gzip-compressed with a ``.tar.gz`` / ``.tgz`` name) holds, first,
``cpd_viewer_backup.json`` (format, time, source, the sha256 and size of every other member,
what was left out), then ``workspace.json``, ``cpd_viewer.sqlite``, the model files the
database registers (``models/*.pt`` + ``*.json``) and, when asked, ``features/features.sqlite``
and the scan files under the workspace (``scans/...``).

Consistency: the labels database (and the feature cache) are copied with SQLite's online backup
API (``Connection.backup``), a snapshot of committed transactions while other processes keep
writing; the models are those the *snapshot* registers, whose files are complete before their
row exists (``models.save_and_register``), so the archive never has a row without its files.
``workspace.json`` is copied once and hashed from the copy. The archive is written to a
temporary name and renamed (``cpd_viewer.atomic``).

Restore refuses a ``DEST`` that exists and is not an empty directory, extracts into a temporary
directory beside it (regular files only; every name must be listed in the manifest, none may be
absolute or contain ``..``), checks each file's sha256 and size, the database's and cache's
``PRAGMA integrity_check``, each model's weights against its sidecar and ``workspace.json``, and
only then renames the directory to ``DEST``. On any failure nothing is left at ``DEST``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tarfile
import tempfile
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path, PurePosixPath
from typing import IO, Any

from cpd_viewer import __version__
from cpd_viewer.atomic import atomic_write, fsync_dir, write_bytes
from cpd_viewer.errors import CpdError, one_line
from cpd_viewer.store import DB_FILE, FeatureCache, LabelStore
from cpd_viewer.store.features import CACHE_FILE

from .models import check_model_files, model_path
from .settings import SETTINGS_FILE, SUBDIRS, WorkspaceError, read_settings

BACKUP_FORMAT = "cpd_viewer.backup/1"
MANIFEST = "cpd_viewer_backup.json"
"""The first member of every archive."""
_CHUNK = 1 << 20


@dataclass
class BackupReport:
    """What ``backup_workspace`` wrote."""

    path: Path
    files: int = 0
    """Members besides the manifest."""
    bytes: int = 0
    """Their total size (uncompressed)."""
    scans: int = 0
    labels: int = 0
    """Current labels in the snapshot."""
    models: int = 0
    features: bool = False
    scan_files: int = 0
    """Scan files included (``include_scans``)."""
    skipped: list[str] = field(default_factory=list)
    """What could not be included, one line each (a registered model whose file is missing, a
    scan outside the workspace)."""

    def summary(self) -> str:
        """One line for the CLI."""
        s = (
            f"{self.path}: {self.files} files, {self.bytes / 1e6:.1f} MB; {self.scans} scans, {self.labels} labels, "
            f"{self.models} models"
        )
        if self.features:
            s += ", feature cache"
        if self.scan_files:
            s += f", {self.scan_files} scan files"
        if self.skipped:
            s += f"; {len(self.skipped)} skipped"
        return s


def _sha256(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
            n += len(chunk)
    return h.hexdigest(), n


def _open_tar(fh: IO[bytes], path: Path) -> tarfile.TarFile:
    if path.name.lower().endswith((".tar.gz", ".tgz")):
        return tarfile.open(fileobj=fh, mode="w:gz")
    return tarfile.open(fileobj=fh, mode="w")


def backup_workspace(
    root: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    include_features: bool = False,
    include_scans: bool = False,
) -> BackupReport:
    """Write a backup archive of the workspace at ``root`` (see the module docstring).

    Args:
        root: The workspace (it may be in use by the app or a labelling process).
        out: The archive file (``.tar``, ``.tar.gz``, ``.tgz``); an existing directory gets
            ``<workspace name>-<UTC time>.tar`` inside it.
        include_features: Also the feature cache (recomputable, often the largest part).
        include_scans: Also the scan files inside the workspace (scans imported without
            copying stay where they are and are listed in ``skipped``).

    Returns:
        What went in.

    Raises:
        WorkspaceError: Not a workspace, or the archive cannot be written (one line).
        StoreError: The database cannot be read.
    """
    rootp = Path(root).resolve()
    settings = read_settings(rootp)
    dest = Path(out)
    if dest.is_dir():
        dest = dest / f"{settings.name}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}.tar"
    if not dest.parent.is_dir():
        raise WorkspaceError(f"{dest}: directory {dest.parent} does not exist")
    rep = BackupReport(dest)
    with tempfile.TemporaryDirectory(prefix=".cpd-backup-", dir=dest.parent) as tmpd:
        tmp = Path(tmpd)
        members: list[tuple[str, Path]] = []
        settings_copy = tmp / SETTINGS_FILE
        write_bytes(settings_copy, (rootp / SETTINGS_FILE).read_bytes())
        members.append((SETTINGS_FILE, settings_copy))
        with LabelStore(rootp / DB_FILE, create=False) as live:
            live.backup(tmp / DB_FILE)
        members.append((DB_FILE, tmp / DB_FILE))
        with LabelStore(tmp / DB_FILE, create=False) as snap:  # what the archive says, from the snapshot
            counts = snap.counts()
            rep.scans, rep.labels = counts.total, counts.labelled
            for rec in snap.list_models():
                p = model_path(rootp, rec)
                if p is None:
                    continue
                why = check_model_files(rootp, rec)
                if why is not None or not p.resolve().is_relative_to(rootp):
                    rep.skipped.append(why or f"model v{rec.version}: {p} is outside the workspace")
                    continue
                for f in (p, p.with_suffix(".json")):
                    members.append((f.resolve().relative_to(rootp).as_posix(), f))
                rep.models += 1
            scans = snap.list_scans("all") if include_scans else []
        cache_file = rootp / "features" / CACHE_FILE
        if include_features and cache_file.is_file():
            with FeatureCache(rootp / "features") as cache:
                cache.backup(tmp / CACHE_FILE)
            members.append((f"features/{CACHE_FILE}", tmp / CACHE_FILE))
            rep.features = True
        for row in scans:
            p = Path(row.scan.path)
            full = (p if p.is_absolute() else rootp / p).resolve()
            if not full.is_relative_to(rootp) or not full.is_file():
                why = "missing" if full.is_relative_to(rootp) else "outside the workspace"
                rep.skipped.append(f"scan {row.scan.id}: {row.scan.path} is {why}")
                continue
            members.append((full.relative_to(rootp).as_posix(), full))
            rep.scan_files += 1
        files: dict[str, dict[str, Any]] = {}
        for arc, path in members:
            sha, size = _sha256(path)
            files[arc] = {"sha256": sha, "size": size}
        rep.files, rep.bytes = len(files), sum(f["size"] for f in files.values())
        manifest = {
            "format": BACKUP_FORMAT, "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "cpd_viewer_version": __version__, "workspace": str(rootp), "name": settings.name,
            "scans": rep.scans, "labels": rep.labels, "models": rep.models, "features": rep.features,
            "scan_files": rep.scan_files, "skipped": rep.skipped, "files": files,
        }  # fmt: skip
        blob = json.dumps(manifest, indent=1).encode() + b"\n"
        try:
            with atomic_write(dest, "wb", mkdir=False) as fh, _open_tar(fh, dest) as tar:
                _add(tar, MANIFEST, len(blob), _BytesReader(blob))
                for arc, path in members:
                    with open(path, "rb") as src:
                        _add(tar, arc, files[arc]["size"], src)
        except (OSError, tarfile.TarError) as err:
            raise WorkspaceError(f"{dest}: cannot write the backup ({one_line(err)})") from err
    return rep


class _BytesReader:
    def __init__(self, data: bytes) -> None:
        self._data, self._pos = data, 0

    def read(self, n: int = -1) -> bytes:
        """Up to ``n`` bytes (all that is left when negative)."""
        end = len(self._data) if n < 0 else self._pos + n
        out = self._data[self._pos : end]
        self._pos += len(out)
        return out


def _add(tar: tarfile.TarFile, name: str, size: int, src: Any) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mode, info.mtime = size, 0o644, int(time.time())
    tar.addfile(info, src)


def _safe_name(name: str) -> str:
    p = PurePosixPath(name)
    if p.is_absolute() or "\\" in name or any(part in ("", ".", "..") for part in p.parts) or not p.parts:
        raise WorkspaceError(f"unsafe member name {name!r}")
    return p.as_posix()


def _copy_checked(src: IO[bytes], dest: Path, expected: dict[str, Any]) -> None:
    h = hashlib.sha256()
    n = 0
    with atomic_write(dest, "wb") as fh:
        while chunk := src.read(_CHUNK):
            h.update(chunk)
            n += len(chunk)
            if n > int(expected["size"]):
                break
            fh.write(chunk)
        if n != int(expected["size"]) or h.hexdigest() != expected["sha256"]:
            raise WorkspaceError(f"{dest.name}: content does not match the manifest (corrupt archive)")


def restore_workspace(archive: str | os.PathLike[str], dest: str | os.PathLike[str]) -> Path:
    """Restore a ``backup_workspace`` archive into ``dest`` (see the module docstring).

    Returns:
        ``dest``, a workspace ``Workspace.open`` accepts.

    Raises:
        WorkspaceError: ``dest`` is not empty, or the archive is not a whole cpd_viewer backup
            (one line saying what is wrong); nothing is written to ``dest`` then.
    """
    src, target = Path(archive), Path(dest)
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise WorkspaceError(f"{target}: exists and is not empty; restore into a new or empty directory")
    if not src.is_file():
        raise WorkspaceError(f"{src}: no such backup file")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.restore-", dir=target.parent))
    try:
        try:
            _extract(src, tmp)
        except (
            OSError,
            EOFError,
            tarfile.TarError,
            json.JSONDecodeError,
            UnicodeDecodeError,
            KeyError,
            TypeError,
            ValueError,
        ) as err:
            raise WorkspaceError(f"{src}: not a readable cpd_viewer backup ({one_line(err)})") from err
        _verify(tmp)
        for sub in SUBDIRS:
            (tmp / sub).mkdir(exist_ok=True)
        try:
            os.replace(tmp, target)  # an empty directory is replaced, a non-empty one refused
        except OSError as err:
            raise WorkspaceError(f"{target}: cannot restore there ({one_line(err)})") from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(target.parent)
    return target


def _extract(src: Path, tmp: Path) -> None:
    with tarfile.open(src, "r:*") as tar:
        first = tar.next()
        if first is None or first.name != MANIFEST or not first.isfile():
            raise WorkspaceError(f"{src}: not a cpd_viewer backup (no {MANIFEST} first)")
        fh = tar.extractfile(first)
        manifest = json.loads(fh.read(1 << 24).decode("utf-8")) if fh is not None else {}
        if manifest.get("format") != BACKUP_FORMAT:
            raise WorkspaceError(f"{src}: backup format {manifest.get('format')!r}, expected {BACKUP_FORMAT!r}")
        files: dict[str, dict[str, Any]] = manifest["files"]
        seen: set[str] = set()
        while (m := tar.next()) is not None:
            if m.isdir():
                continue
            try:
                name = _safe_name(m.name)
            except WorkspaceError as err:
                raise WorkspaceError(f"{src}: {err}") from None
            if not m.isfile():
                raise WorkspaceError(f"{src}: member {name} is not a regular file")
            if name not in files or name in seen:
                raise WorkspaceError(f"{src}: member {name} is {'repeated' if name in seen else 'not in the manifest'}")
            data = tar.extractfile(m)
            if data is None:
                raise WorkspaceError(f"{src}: member {name} has no data")
            try:
                _copy_checked(data, tmp / name, files[name])
            except WorkspaceError as err:
                raise WorkspaceError(f"{src}: {err}") from None
            seen.add(name)
        missing = sorted(set(files) - seen)
        if missing:
            raise WorkspaceError(f"{src}: truncated backup, {len(missing)} files missing (first: {missing[0]})")
        for required in (SETTINGS_FILE, DB_FILE):
            if required not in seen:
                raise WorkspaceError(f"{src}: the backup has no {required}")


def _verify(tmp: Path) -> None:
    read_settings(tmp)
    try:
        with LabelStore(tmp / DB_FILE, create=False) as store:
            ok = store.integrity_check()
            models = store.list_models()
        if ok != "ok":
            raise WorkspaceError(f"{DB_FILE} in the backup fails the integrity check: {ok}")
        for rec in models:
            p = model_path(tmp, rec)
            if p is not None and p.resolve().is_relative_to(tmp.resolve()):
                why = check_model_files(tmp, rec)
                if why is not None and (p.exists() or p.with_suffix(".json").exists()):
                    raise WorkspaceError(f"backup: {why}")
        if (tmp / "features" / CACHE_FILE).exists():
            with FeatureCache(tmp / "features") as cache:
                ok = cache.integrity_check()
            if ok != "ok":
                raise WorkspaceError(f"features/{CACHE_FILE} in the backup fails the integrity check: {ok}")
    except WorkspaceError:
        raise
    except CpdError as err:
        raise WorkspaceError(f"backup: {err}") from err


__all__ = ["BACKUP_FORMAT", "MANIFEST", "BackupReport", "backup_workspace", "restore_workspace"]
