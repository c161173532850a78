"""The dataset-scale feature cache, keyed by (scan content sha256, pipeline config hash).

Feature vectors are float32 blobs in one SQLite file (``ROOT/features.sqlite``, WAL mode): each
``put`` is one transaction, so an entry is either fully there or absent, and several extraction
processes can write at once (writers queue on ``BEGIN IMMEDIATE``). A scan whose pipeline failed
is stored as a *failure* (stage + message, no vector): it is skipped by the extractor next time,
reported by ``failures()`` / ``load_matrix().failed`` and never turned into zeros.

Measured on this 2-core machine (ext4; 3,500 entries x p = 4,000 float32 = 56 MB;
``tests/store/measure_feature_cache.py``, not collected by pytest): blobs in SQLite, one ``put``
transaction each (synchronous=NORMAL): write 0.63 s, ``load_matrix`` of all 0.11-0.18 s, one
60 MB file. One ``.npy`` per entry (temporary name + ``os.replace``) plus a SQLite index: write
0.36-0.47 s, read 0.19-0.24 s, 3,500 files and two places to keep consistent. Both are negligible
next to extraction (~1 s per scan), so the single atomic file wins.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.errors import StoreError
from cpd_viewer.jsonable import dumps

from ._sqlite import Database, utc_now

CACHE_FILE = "features.sqlite"
APPLICATION_ID = 0x43504446  # "CPDF"
_CHUNK = 500  # keys per IN (...) query, below SQLite's variable limit

MIGRATIONS: list[tuple[str, ...]] = [  # entry v upgrades v -> v + 1; never edit a shipped one
    (
        f"PRAGMA application_id = {APPLICATION_ID}",
        """CREATE TABLE entries (id INTEGER PRIMARY KEY,
            sha256 TEXT NOT NULL, config_hash TEXT NOT NULL,
            ok INTEGER NOT NULL CHECK (ok IN (0, 1)),
            n INTEGER NOT NULL CHECK (n >= 0),
            failed_stage TEXT, message TEXT,
            diagnostics TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(diagnostics)),
            created_at TEXT NOT NULL,
            features BLOB,  -- little-endian float32 x n; last, so scans of the other columns skip it
            UNIQUE (sha256, config_hash),
            CHECK ((ok = 1 AND failed_stage IS NULL AND length(features) = 4 * n)
                OR (ok = 0 AND failed_stage IS NOT NULL AND features IS NULL AND n = 0)))""",
        "CREATE INDEX entries_config ON entries (config_hash, ok)",
    ),
]


def sha256_file(path: str | Path) -> str:
    """SHA-256 of a file's content, streamed (constant memory, ~1.5 GB/s).

    Args:
        path: Any file.

    Returns:
        64 lowercase hex digits: the scan's identity in the store and the cache.

    Raises:
        StoreError: The file cannot be read (one line naming it).
    """
    try:
        with open(path, "rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()
    except OSError as err:
        raise StoreError(f"{path}: cannot hash ({err.strerror or err})") from err


def dumps_json(obj: Any) -> str:
    """JSON accepting numpy scalars/arrays and paths, keys sorted; NaN and inf become null."""
    return dumps(obj, sort_keys=True)


def _check_key(sha256: str, config_hash: str) -> None:
    if not (isinstance(sha256, str) and len(sha256) == 64 and all(c in "0123456789abcdef" for c in sha256)):
        raise ValueError(f"sha256 must be 64 lowercase hex digits, got {sha256!r}")
    if not (isinstance(config_hash, str) and config_hash):
        raise ValueError(f"config_hash must be a non-empty string, got {config_hash!r}")


@dataclass(frozen=True)
class CacheEntry:
    """One cache entry: a feature vector, or the record of a failed pipeline run."""

    sha256: str
    config_hash: str
    features: np.ndarray | None = field(compare=False)
    """Shape (n,) float32, or None for a failure."""
    diagnostics: dict[str, Any] = field(default_factory=dict, compare=False)
    """Small JSON of stage diagnostics (ICP fitness, rod point count, ...)."""
    failed_stage: str | None = None
    message: str | None = None
    created_at: str = ""

    @property
    def ok(self) -> bool:
        """True when the entry holds features."""
        return self.failed_stage is None


@dataclass(frozen=True)
class FeatureMatrix:
    """Features of several scans stacked for training or evaluation."""

    X: np.ndarray
    """Shape (n_kept, p) float32, rows in the order of ``sha256``."""
    sha256: list[str]
    """The scans kept (features present), in row order."""
    failed: dict[str, str]
    """Excluded scans whose pipeline failed: sha256 -> ``"stage: message"``."""
    missing: list[str]
    """Excluded scans with no cache entry (not computed yet)."""


@dataclass(frozen=True)
class CacheStats:
    """What the cache holds."""

    entries: int
    ok: int
    failed: int
    feature_bytes: int
    file_bytes: int
    """Size of the database file plus its WAL."""
    per_config: dict[str, tuple[int, int]]
    """config hash -> (ok, failed)."""
    failed_per_stage: dict[str, int]


class FeatureCache:
    """Feature vectors per (scan sha256, config hash) in ``root_dir/features.sqlite``.

    Thread-safe; safe for several processes (e.g. 2 extraction workers) on the same directory.

    Args:
        root_dir: Directory of the cache (created when missing), e.g. ``WORKSPACE/features``.
        busy_timeout_ms: How long a writer waits for another process.

    Raises:
        StoreError: The cache file is not a cache, is corrupt, or has a newer schema.
    """

    def __init__(self, root_dir: str | Path, *, busy_timeout_ms: int = 30_000) -> None:
        self.root = Path(root_dir)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise StoreError(f"{self.root}: cannot create feature cache directory ({err.strerror or err})") from err
        self.path = self.root / CACHE_FILE
        # Recomputable data: NORMAL survives a killed process, may lose the last commits on power loss.
        self._db = Database(
            self.path,
            kind="feature cache",
            application_id=APPLICATION_ID,
            migrations=MIGRATIONS,
            synchronous="NORMAL",
            busy_timeout_ms=busy_timeout_ms,
        )

    # -- writing -----------------------------------------------------------------------------
    def put(
        self,
        sha256: str,
        config_hash: str,
        features: npt.ArrayLike,
        diagnostics: Mapping[str, Any] | None = None,
    ) -> None:
        """Store (or replace) the feature vector of one scan under one config, atomically.

        Args:
            sha256: Scan content hash.
            config_hash: Pipeline config hash (``cpd_viewer.config.config_hash``).
            features: Shape (p,), finite; stored as float32.
            diagnostics: Small JSON-able dict.

        Raises:
            ValueError: Bad key, features not 1-D, empty or not finite (record a failure instead).
        """
        self.put_many([self._entry(sha256, config_hash, features, diagnostics)])

    def put_failure(
        self,
        sha256: str,
        config_hash: str,
        stage: str,
        message: str,
        diagnostics: Mapping[str, Any] | None = None,
    ) -> None:
        """Record that the pipeline failed on this scan under this config (replaces any entry).

        Args:
            stage: The stage that failed (``StageError.stage``), e.g. ``"crop"``.
            message: One line: why.
        """
        _check_key(sha256, config_hash)
        if not stage:
            raise ValueError("stage must be a non-empty string")
        entry = CacheEntry(sha256, config_hash, None, dict(diagnostics or {}), str(stage), str(message))
        self.put_many([entry])

    def put_many(self, entries: Iterable[CacheEntry]) -> int:
        """Store several entries in one transaction (all or none). Returns how many."""
        # sha256, config_hash, ok, n, failed_stage, message, diagnostics, created_at, features
        rows: list[tuple[str, str, int, int, str | None, str | None, str, str, bytes | None]] = []
        now = utc_now()
        for e in entries:
            _check_key(e.sha256, e.config_hash)
            if e.failed_stage is None:
                vec = self._vector(e.features)
                rows.append(
                    (e.sha256, e.config_hash, 1, vec.size, None, None, dumps_json(e.diagnostics), now, vec.tobytes())
                )
            else:
                rows.append(
                    (e.sha256, e.config_hash, 0, 0, e.failed_stage, e.message, dumps_json(e.diagnostics), now, None)
                )
        with self._db.transaction() as db:
            db.executemany(
                """INSERT INTO entries (sha256, config_hash, ok, n, failed_stage, message, diagnostics,
                                        created_at, features)
                   VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)
                   ON CONFLICT (sha256, config_hash) DO UPDATE SET ok = excluded.ok, n = excluded.n,
                     failed_stage = excluded.failed_stage, message = excluded.message,
                     diagnostics = excluded.diagnostics, created_at = excluded.created_at,
                     features = excluded.features""",
                rows,
            )
        return len(rows)

    def discard(self, sha256: str, config_hash: str) -> bool:
        """Remove one entry (e.g. to retry a failure after a fix). Returns whether it existed."""
        with self._db.transaction() as db:
            cur = db.execute("DELETE FROM entries WHERE sha256 = ? AND config_hash = ?", (sha256, config_hash))
        return cur.rowcount > 0

    @staticmethod
    def _entry(
        sha256: str, config_hash: str, features: npt.ArrayLike, diagnostics: Mapping[str, Any] | None
    ) -> CacheEntry:
        return CacheEntry(sha256, config_hash, FeatureCache._vector(features), dict(diagnostics or {}))

    @staticmethod
    def _vector(features: npt.ArrayLike | None) -> np.ndarray:
        if features is None:
            raise ValueError("features are None: use put_failure() for a scan whose pipeline failed")
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 1 or x.size == 0:
            raise ValueError(f"features must have shape (p,) with p > 0, got {x.shape}")
        if not (np.isfinite(x).all() and (np.abs(x) <= np.finfo(np.float32).max).all()):
            raise ValueError("features contain NaN, inf or values beyond float32: record a failure instead")
        return x.astype("<f4")

    # -- reading -----------------------------------------------------------------------------
    _COLUMNS = "sha256, config_hash, n, failed_stage, message, diagnostics, created_at, features"

    def _row(self, row: tuple[Any, ...]) -> CacheEntry:
        sha, cfg, n, stage, message, diagnostics, created_at, blob = row
        features = None
        if stage is None:
            if blob is None or len(blob) != 4 * n:
                raise StoreError(f"{self.path}: entry {sha[:12]}/{cfg} has a truncated feature vector")
            features = np.frombuffer(blob, dtype="<f4").astype(np.float32)  # a writable native copy
        return CacheEntry(sha, cfg, features, json.loads(diagnostics), stage, message, created_at)

    def get(self, sha256: str, config_hash: str) -> CacheEntry | None:
        """The entry of one scan under one config (features or failure), or None when absent."""
        with self._db.read() as db:
            row = db.execute(
                f"SELECT {self._COLUMNS} FROM entries WHERE sha256 = ? AND config_hash = ?", (sha256, config_hash)
            ).fetchone()
        return None if row is None else self._row(row)

    def get_many(self, sha256s: Iterable[str], config_hash: str) -> dict[str, CacheEntry]:
        """Entries of several scans under one config: sha256 -> entry; absent scans are left out."""
        keys = list(dict.fromkeys(sha256s))
        out: dict[str, CacheEntry] = {}
        with self._db.read() as db:
            for i in range(0, len(keys), _CHUNK):
                chunk = keys[i : i + _CHUNK]
                marks = ",".join("?" * len(chunk))
                for row in db.execute(
                    f"SELECT {self._COLUMNS} FROM entries WHERE config_hash = ? AND sha256 IN ({marks})",
                    (config_hash, *chunk),
                ):
                    entry = self._row(row)
                    out[entry.sha256] = entry
        return out

    def __contains__(self, key: object) -> bool:
        """``(sha256, config_hash) in cache``: computed already, successfully or not."""
        if not (isinstance(key, tuple) and len(key) == 2):
            raise TypeError("use (sha256, config_hash) in cache")
        with self._db.read() as db:
            return db.execute("SELECT 1 FROM entries WHERE sha256 = ? AND config_hash = ?", key).fetchone() is not None

    def missing(self, sha256s: Iterable[str], config_hash: str) -> list[str]:
        """The scans (in the given order) with no entry under this config: the extractor's to-do list."""
        keys = list(dict.fromkeys(sha256s))
        present: set[str] = set()
        with self._db.read() as db:
            for i in range(0, len(keys), _CHUNK):
                chunk = keys[i : i + _CHUNK]
                marks = ",".join("?" * len(chunk))
                present.update(
                    r[0]
                    for r in db.execute(
                        f"SELECT sha256 FROM entries WHERE config_hash = ? AND sha256 IN ({marks})",
                        (config_hash, *chunk),
                    )
                )
        return [k for k in keys if k not in present]

    def failures(self, config_hash: str | None = None) -> list[CacheEntry]:
        """Every failure record (of one config, or all), oldest first."""
        sql = f"SELECT {self._COLUMNS} FROM entries WHERE ok = 0"
        args: tuple[Any, ...] = ()
        if config_hash is not None:
            sql, args = sql + " AND config_hash = ?", (config_hash,)
        with self._db.read() as db:
            return [self._row(r) for r in db.execute(sql + " ORDER BY created_at, id", args)]

    def index(
        self, config_hash: str, *, sha256s: Iterable[str] | None = None
    ) -> list[tuple[str, bool, int, str | None, str | None, str]]:
        """Metadata of every entry under a config (or of the given scans), without the vectors.

        Returns:
            Rows ``(sha256, ok, n, failed_stage, message, created_at)``, in insertion order.
        """
        sql = "SELECT id, sha256, ok, n, failed_stage, message, created_at FROM entries WHERE config_hash = ?"
        with self._db.read() as db:
            if sha256s is None:
                rows = db.execute(sql + " ORDER BY id", (config_hash,)).fetchall()
            else:
                keys = list(dict.fromkeys(sha256s))
                rows = []
                for i in range(0, len(keys), _CHUNK):
                    chunk = keys[i : i + _CHUNK]
                    marks = ",".join("?" * len(chunk))
                    rows += db.execute(sql + f" AND sha256 IN ({marks})", (config_hash, *chunk)).fetchall()
                rows.sort()
        return [(s, bool(ok), n, st, m, c) for _, s, ok, n, st, m, c in rows]

    def load_matrix(self, sha256s: Iterable[str], config_hash: str) -> FeatureMatrix:
        """Stack the features of several scans; failed and missing scans are excluded and listed.

        Raises:
            StoreError: The kept vectors have different lengths (mixed p under one config hash).
        """
        keys = list(dict.fromkeys(sha256s))
        entries = self.get_many(keys, config_hash)
        kept: list[str] = []
        rows: list[np.ndarray] = []
        failed: dict[str, str] = {}
        missing: list[str] = []
        for k in keys:
            e = entries.get(k)
            if e is None:
                missing.append(k)
            elif not e.ok:
                failed[k] = f"{e.failed_stage}: {e.message}"
            elif e.features is None:  # cannot happen: an ok entry is stored with its vector
                raise StoreError(f"{self.path}: entry {k} under config {config_hash} is ok but has no features")
            else:
                kept.append(k)
                rows.append(e.features)
        if len({r.size for r in rows}) > 1:
            raise StoreError(f"{self.path}: feature lengths differ under config {config_hash}")
        X = np.stack(rows).astype(np.float32, copy=False) if rows else np.zeros((0, 0), np.float32)
        return FeatureMatrix(X, kept, failed, missing)

    def lookup(self, config_hash: str) -> Callable[[str], np.ndarray | None]:
        """A ``sha256 -> features or None`` callable (for ``LabelStore.export_labels_csv``)."""

        def features_of(sha256: str) -> np.ndarray | None:
            e = self.get(sha256, config_hash)
            return None if e is None else e.features

        return features_of

    def stats(self) -> CacheStats:
        """Counts per config and stage, and sizes."""
        with self._db.read() as db:
            per: dict[str, tuple[int, int]] = {}
            for cfg, ok, failed in db.execute(
                "SELECT config_hash, sum(ok), sum(1 - ok) FROM entries GROUP BY config_hash ORDER BY config_hash"
            ):
                per[cfg] = (int(ok), int(failed))
            stages = dict(
                db.execute("SELECT failed_stage, count(*) FROM entries WHERE ok = 0 GROUP BY failed_stage").fetchall()
            )
            feature_bytes = db.execute("SELECT coalesce(sum(4 * n), 0) FROM entries").fetchone()[0]
        size = sum(p.stat().st_size for p in (self.path, Path(f"{self.path}-wal")) if p.exists())
        ok = sum(v[0] for v in per.values())
        failed = sum(v[1] for v in per.values())
        return CacheStats(ok + failed, ok, failed, int(feature_bytes), size, per, stages)

    def integrity_check(self) -> str:
        """``"ok"`` when the cache file is sound."""
        return self._db.integrity_check()

    def backup(self, path: str | Path) -> Path:
        """A consistent single-file copy of the cache via ``Connection.backup`` (temporary name,
        then rename), safe while extraction workers write."""
        return self._db.backup(path)

    def close(self) -> None:
        """Close the connection."""
        self._db.close()

    def __enter__(self) -> FeatureCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FeatureCache({str(self.root)!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickling (e.g. to a spawned worker) re-opens the cache by path in the receiving process."""
        return (FeatureCache, (self.root,), None, None, None)


__all__ = ["CacheEntry", "CacheStats", "FeatureCache", "FeatureMatrix", "sha256_file"]
