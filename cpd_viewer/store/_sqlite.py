"""SQLite plumbing shared by ``LabelStore`` and ``FeatureCache``.

One connection per object, opened with ``isolation_level=None`` (we issue ``BEGIN`` ourselves),
guarded by a re-entrant lock because viser callbacks run on many threads. Writers take
``BEGIN IMMEDIATE`` so that two processes on the same file queue on the busy timeout instead of
failing on a lock upgrade; WAL mode lets readers proceed while one process writes.

Every ``sqlite3.Error`` leaving this module is turned into a one-line ``StoreError`` naming the
file: a caller (CLI, GUI notification) never sees a bare ``sqlite3`` exception.
"""

from __future__ import annotations

import os
import random
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import TypeVar

from cpd_viewer.atomic import atomic_path
from cpd_viewer.errors import StoreError, one_line

T = TypeVar("T")

Migrations = Sequence[Sequence[str]]
"""Entry ``v`` holds the statements that upgrade ``PRAGMA user_version`` v -> v + 1."""


def utc_now() -> str:
    """Current UTC time, ISO 8601 with milliseconds and a ``Z`` suffix: ``2026-05-09T07:35:25.123Z``."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


class Database:
    """A migrated SQLite file with locked, explicit transactions.

    Args:
        path: The database file. Created (with the current schema) when missing or empty.
        kind: What the file is, for messages ("labels database", "feature cache").
        application_id: ``PRAGMA application_id`` written by the first migration; a SQLite file
            carrying another id (some other program's database) is refused.
        migrations: Append-only list; entry v upgrades v -> v + 1, all entries pending are applied
            in one transaction (all or nothing).
        synchronous: ``FULL`` (fsync the WAL on every commit: survives power loss) or ``NORMAL``
            (survives a killed process, may lose the last commits on power loss).
        busy_timeout_ms: How long a writer waits for another writer before failing.
        create: When False, a missing file is an error instead of a new database.

    Raises:
        StoreError: The file is not SQLite, is corrupt, belongs to another program, has a newer
            schema than this code knows, or a migration failed (the file is then unchanged).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        kind: str,
        application_id: int,
        migrations: Migrations,
        synchronous: str = "FULL",
        busy_timeout_ms: int = 30_000,
        create: bool = True,
    ) -> None:
        self.path = Path(path)
        self.kind = kind
        self.busy_timeout_ms = int(busy_timeout_ms)
        self._lock = threading.RLock()
        self._depth = 0  # > 0 while this object's (locked) thread is inside a transaction
        self._reading = False
        self._pid = os.getpid()
        if self.path.is_dir():
            raise StoreError(f"{self.path}: is a directory, not a {kind} file")
        if not self.path.exists():
            if not create:
                raise StoreError(f"{self.path}: no such {kind}")
            if not self.path.parent.is_dir():
                raise StoreError(f"{self.path}: directory {self.path.parent} does not exist")
        try:
            self.conn = sqlite3.connect(
                self.path, isolation_level=None, check_same_thread=False, timeout=self.busy_timeout_ms / 1000
            )
        except sqlite3.Error as err:
            raise StoreError(f"{self.path}: cannot open {kind} ({one_line(err)})") from err
        try:
            self._open(application_id, migrations, synchronous)
        except StoreError:
            self.conn.close()
            raise
        except sqlite3.DatabaseError as err:
            self.conn.close()
            raise StoreError(f"{self.path}: not a {kind} or corrupt ({one_line(err)})") from err

    # -- opening -----------------------------------------------------------------------------
    def _open(self, application_id: int, migrations: Migrations, synchronous: str) -> None:
        conn = self.conn
        conn.execute(f"PRAGMA busy_timeout = {self.busy_timeout_ms}")
        # Refuse foreign or newer files before changing anything (not even the journal mode).
        conn.execute("BEGIN")  # one snapshot: another process may be creating the file right now
        try:
            self._check_header(conn, application_id, len(migrations))
        finally:
            if conn.in_transaction:
                conn.execute("COMMIT")
        mode = self._retry_busy(lambda: conn.execute("PRAGMA journal_mode = WAL").fetchone()[0])
        if str(mode).lower() != "wal":
            raise StoreError(f"{self.path}: cannot switch to WAL mode (got {mode!r}; a network file system?)")
        conn.execute(f"PRAGMA synchronous = {synchronous}")
        conn.execute("PRAGMA foreign_keys = ON")
        self._migrate(application_id, migrations)

    def _retry_busy(self, fn: Callable[[], T]) -> T:
        """Run ``fn``, retrying while SQLite reports a lock: switching a file to WAL needs an
        exclusive lock and fails at once (no busy handler) while another process opens it."""
        deadline = time.monotonic() + self.busy_timeout_ms / 1000
        delay = 0.005
        while True:
            try:
                return fn()
            except sqlite3.OperationalError as err:
                if ("locked" not in str(err) and "busy" not in str(err)) or time.monotonic() > deadline:
                    raise
            time.sleep(delay * (0.5 + random.random()))
            delay = min(delay * 2, 0.1)

    def _check_header(self, db: sqlite3.Connection, application_id: int, current: int) -> int:
        """Check the file is ours and not newer; returns its schema version (0: a new file)."""
        # Reading the header is what fails on a file that is not SQLite ("file is not a database").
        app_id = db.execute("PRAGMA application_id").fetchone()[0]
        version = db.execute("PRAGMA user_version").fetchone()[0]
        n_objects = db.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
        if app_id != application_id and (app_id != 0 or version != 0 or n_objects != 0):
            raise StoreError(
                f"{self.path}: a SQLite file, but not a cpd_viewer {self.kind} (application_id {app_id:#x})"
            )
        if version > current:
            raise StoreError(
                f"{self.path}: schema v{version} is newer than this cpd_viewer understands (v{current}); "
                "upgrade cpd_viewer to open it"
            )
        return int(version)

    def _migrate(self, application_id: int, migrations: Migrations) -> None:
        with self.transaction() as db:  # another process may have migrated meanwhile: re-check inside
            version = self._check_header(db, application_id, len(migrations))
            for v in range(version, len(migrations)):
                for statement in migrations[v]:
                    try:
                        db.execute(statement)
                    except sqlite3.Error as err:
                        raise StoreError(
                            f"{self.path}: migration v{v} -> v{v + 1} failed, database left at v{version} "
                            f"({one_line(err)})"
                        ) from err
                db.execute(f"PRAGMA user_version = {v + 1}")

    # -- transactions ----------------------------------------------------------------------
    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """A write transaction: ``BEGIN IMMEDIATE`` ... ``COMMIT``, or ``ROLLBACK`` on any error.

        Re-entrant: nested use in the same thread becomes a ``SAVEPOINT`` (an inner failure rolls
        back the inner part only if the caller catches it). ``sqlite3`` errors become ``StoreError``.
        """
        with self._lock:
            self._check_process()
            if self._reading:
                raise RuntimeError("cannot write inside a read() block")  # would upgrade a read lock
            if self._depth:
                name = f"sp{self._depth}"
                self.conn.execute(f"SAVEPOINT {name}")
                self._depth += 1
                try:
                    yield self.conn
                except BaseException:
                    self.conn.execute(f"ROLLBACK TO {name}")
                    self.conn.execute(f"RELEASE {name}")
                    raise
                else:
                    self.conn.execute(f"RELEASE {name}")
                finally:
                    self._depth -= 1
                return
            try:
                self.conn.execute("BEGIN IMMEDIATE")
            except sqlite3.Error as err:
                raise self._error(err) from err
            self._depth = 1
            try:
                yield self.conn
                self.conn.execute("COMMIT")
            except BaseException as err:
                if self.conn.in_transaction:
                    self.conn.execute("ROLLBACK")
                if isinstance(err, sqlite3.Error):
                    raise self._error(err) from err
                raise
            finally:
                self._depth = 0

    @contextmanager
    def read(self) -> Iterator[sqlite3.Connection]:
        """A read snapshot: several queries see one committed state (deferred ``BEGIN``)."""
        with self._lock:
            self._check_process()
            if self._depth:  # already inside a transaction of this thread
                yield self.conn
                return
            try:
                self.conn.execute("BEGIN")
                self._depth, self._reading = 1, True
                yield self.conn
            except sqlite3.Error as err:
                raise self._error(err) from err
            finally:
                self._depth, self._reading = 0, False
                if self.conn.in_transaction:
                    self.conn.execute("COMMIT")

    def _check_process(self) -> None:
        # A SQLite connection must not cross fork(): using it in the child can corrupt the file.
        if os.getpid() != self._pid:
            raise StoreError(
                f"{self.path}: opened in process {self._pid}, used in {os.getpid()}; open it again in each worker"
            )

    def _error(self, err: sqlite3.Error) -> StoreError:
        text = one_line(err)
        if "locked" in text or "busy" in text:
            text += f" (another process held the write lock longer than {self.busy_timeout_ms / 1000:g} s)"
        return StoreError(f"{self.path}: {text}")

    # -- maintenance -------------------------------------------------------------------------
    @property
    def schema_version(self) -> int:
        """``PRAGMA user_version`` of the file."""
        with self.read() as db:
            return int(db.execute("PRAGMA user_version").fetchone()[0])

    def integrity_check(self) -> str:
        """``PRAGMA integrity_check`` joined into one string: ``"ok"`` when the file is sound."""
        with self.read() as db:
            rows = db.execute("PRAGMA integrity_check").fetchall()
        return "; ".join(str(r[0]) for r in rows)

    def backup(self, dest: str | Path) -> Path:
        """Copy the database to ``dest`` with ``Connection.backup`` (a consistent snapshot).

        Written to a temporary name beside ``dest`` then renamed, as a single file (rollback
        journal mode), so it can be mailed or archived as is.
        """
        dest = Path(dest)
        if not dest.parent.is_dir():
            raise StoreError(f"{dest}: directory {dest.parent} does not exist")
        try:
            with atomic_path(dest, mkdir=False) as tmp:
                target = sqlite3.connect(tmp, isolation_level=None)
                try:
                    with self._lock:
                        self._check_process()
                        self.conn.backup(target)
                    target.execute("PRAGMA journal_mode = DELETE")
                finally:
                    target.close()
        except sqlite3.Error as err:
            raise StoreError(f"{dest}: backup of {self.path} failed ({one_line(err)})") from err
        return dest

    def close(self) -> None:
        """Close the connection (the last one in the last process checkpoints the WAL)."""
        with self._lock:
            self.conn.close()
