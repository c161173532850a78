"""``LabelStore`` part: per-config pipeline status of each scan and the feature-cache index.

Two databases, on purpose. The feature cache (``WORKSPACE/features/features.sqlite``) is the
source: its entries say, per (scan content, config key), whether a vector was computed or which
stage failed. It is keyed by content, recomputable (``synchronous=NORMAL``; deleting it loses
nothing but time) and written by extraction worker processes. The labels database holds people's
work and answers the scan browser in one SQL query that joins labels, flags, predictions *and*
stage status ("a stage failed" filter, ``counts(config_hash=...)``, ``training_set`` leaving
failed scans out). SQLite cannot join across two files without ``ATTACH``ing the cache into every
read of the labels database (and tying the store to the cache's location), so the labels
database keeps a mirror: the ``stage_status`` and ``features`` tables.

The mirror has one writer in the workspace's flow, :meth:`StageStatusMixin.sync_from_cache`
(all entries of a config, or just the scans given), run after the cache was written: the
extraction no longer writes the same rows twice. ``put_stage_status(es)`` remains for callers
without a feature cache (and the tests' fixtures).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ._base import StoreBase, check_name
from ._sqlite import utc_now
from .records import StageStatus

if TYPE_CHECKING:
    from .features import FeatureCache

_UPSERT_STATUS = """INSERT INTO stage_status (scan_id, config_hash, ok, failed_stage, message, updated_at)
    VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (scan_id, config_hash) DO UPDATE SET ok = excluded.ok,
    failed_stage = excluded.failed_stage, message = excluded.message, updated_at = excluded.updated_at"""


@dataclass(frozen=True)
class SyncReport:
    """What ``sync_from_cache`` did."""

    indexed: int
    """Scans with features under the config."""
    failed: int
    """Scans whose pipeline failed (now in ``stage_status``)."""
    not_in_workspace: int
    """Cache entries of scans this workspace does not have."""


class StageStatusMixin(StoreBase):
    """``sync_from_cache`` (the mirror's writer), ``get_stage_status``, ``features_indexed``."""

    def put_stage_status(
        self, scan_id: int, config_hash: str, *, ok: bool, failed_stage: str | None = None, message: str | None = None
    ) -> None:
        """Record whether the pipeline ran on a scan under a config (replaces the previous status).

        For callers without a feature cache; a workspace records statuses with ``sync_from_cache``.
        """
        self.put_stage_statuses(config_hash, [(scan_id, ok, failed_stage, message)])

    def put_stage_statuses(self, config_hash: str, statuses: Iterable[tuple[int, bool, str | None, str | None]]) -> int:
        """Many ``(scan_id, ok, failed_stage, message)`` under one config, in one transaction.

        Returns:
            How many rows were written.

        Raises:
            ValueError: ``failed_stage`` given with ``ok`` True, or missing with ``ok`` False.
        """
        now = utc_now()
        rows = []
        for scan_id, ok, stage, message in statuses:
            if bool(ok) == (stage is not None):
                raise ValueError(f"scan {scan_id}: give failed_stage exactly when ok is False")
            rows.append((int(scan_id), check_name(config_hash, "config_hash"), int(bool(ok)), stage, message, now))
        with self._db.transaction() as db:
            db.executemany(_UPSERT_STATUS, rows)
        return len(rows)

    def get_stage_status(self, scan_id: int, config_hash: str) -> StageStatus | None:
        """The pipeline status of a scan under a config, or None when never run."""
        with self._db.read() as db:
            row = db.execute(
                "SELECT scan_id, config_hash, ok, failed_stage, message, updated_at FROM stage_status "
                "WHERE scan_id = ? AND config_hash = ?",
                (int(scan_id), config_hash),
            ).fetchone()
        return None if row is None else StageStatus(row[0], row[1], bool(row[2]), *row[3:])

    def sync_from_cache(
        self, cache: FeatureCache, config_hash: str, *, sha256s: Iterable[str] | None = None
    ) -> SyncReport:
        """Mirror a feature cache's entries of one config: the feature index and the stage status.

        Workers write the cache; this makes the browser see what they did ("a stage failed"
        filter, features-present counts), in one transaction. Scans without a cache entry keep
        the status they have.

        Args:
            cache: The workspace's feature cache.
            config_hash: The cache key (pipeline config hash, or a feature set's ``feature_key``).
            sha256s: Only these scans (e.g. the ones just computed); None: every entry of the config.

        Returns:
            Counts of the entries mirrored.
        """
        only = None if sha256s is None else list(dict.fromkeys(sha256s))
        entries = cache.index(config_hash, sha256s=only)
        now = utc_now()
        with self._db.transaction() as db:
            by_sha = dict(db.execute("SELECT sha256, id FROM scans").fetchall())
            indexed = failed = other = 0
            if only is None:
                db.execute("DELETE FROM features WHERE config_hash = ?", (config_hash,))
            else:
                db.executemany(
                    "DELETE FROM features WHERE config_hash = ? AND sha256 = ?", [(config_hash, s) for s in only]
                )
            for sha, ok, n, stage, message, created_at in entries:
                scan_id = by_sha.get(sha)
                if scan_id is None:
                    other += 1
                    continue
                if ok:
                    indexed += 1
                    db.execute(
                        "INSERT INTO features (sha256, config_hash, n, path, created_at) VALUES (?, ?, ?, ?, ?)",
                        (sha, config_hash, n, str(cache.path), created_at),
                    )
                else:
                    failed += 1
                db.execute(_UPSERT_STATUS, (scan_id, config_hash, int(ok), stage, message, now))
        return SyncReport(indexed, failed, other)

    def features_indexed(self, config_hash: str) -> dict[str, int]:
        """sha256 -> feature length, for the scans whose features are cached under a config."""
        with self._db.read() as db:
            return dict(db.execute("SELECT sha256, n FROM features WHERE config_hash = ?", (config_hash,)).fetchall())


__all__ = ["StageStatusMixin", "SyncReport"]
