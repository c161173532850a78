"""``LabelStore``: the workspace database (scans, label and flag history, models, predictions).

One SQLite file per workspace (``WORKSPACE/cpd_viewer.sqlite``) shared by every browser tab,
thread and process: WAL mode, foreign keys, a busy timeout, and one ``BEGIN IMMEDIATE``
transaction per write behind a lock (``_sqlite.Database``). The label and flag histories are
append-only (triggers refuse UPDATE and DELETE): a correction is a new label, an undo is a
``'retract'`` event that cancels the latest label. Schema: ``cpd_viewer.store.schema``.

``LabelStore`` is the one public face; its parts live in their own modules (``_base`` lists
them): ``scans``, ``events``, ``models``, ``stage_status``, ``training``, ``labels_csv``,
``references`` (each fastener's reference scan), ``line`` (fasteners on the line, inspections,
batch estimates).
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ._sqlite import Database
from .labels_csv import ImportReport, LabelsCsvMixin
from .line import LineMixin
from .models import ModelsMixin
from .references import ReferencesMixin
from .schema import APPLICATION_ID, MIGRATIONS
from .stage_status import StageStatusMixin, SyncReport
from .training import TrainingArrays, TrainingMixin

DB_FILE = "cpd_viewer.sqlite"
"""The database file name inside a workspace directory."""


class LabelStore(LabelsCsvMixin, TrainingMixin, ModelsMixin, StageStatusMixin, ReferencesMixin, LineMixin):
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


__all__ = ["DB_FILE", "ImportReport", "LabelStore", "SyncReport", "TrainingArrays"]
