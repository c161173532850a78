"""Scan leases: two annotators are not served the same scan by "next".

A lease says "holder is looking at scan N until expires_at" (``time.time()`` seconds). It is not
history: a lease is taken, renewed, released or simply expires. Claims happen inside one
``BEGIN IMMEDIATE`` transaction, so of two browsers asking for the same scan at the same moment
exactly one gets it. Pure SQL on the workspace database (schema v3, ``scan_leases``).
"""

from __future__ import annotations

import time
from collections.abc import Iterable

from cpd_viewer.store.labels import LabelStore

DEFAULT_TTL_S = 180.0
"""A lease lasts this long unless renewed (a browser renews it while it shows the scan)."""


def _now(now: float | None) -> float:
    return time.time() if now is None else float(now)


def claim(
    store: LabelStore,
    scan_id: int,
    holder: str,
    *,
    ttl_s: float = DEFAULT_TTL_S,
    now: float | None = None,
    force: bool = False,
) -> bool:
    """Take (or renew) the lease of a scan.

    Args:
        store: The workspace store.
        scan_id: The scan.
        holder: Who takes it (one id per browser session).
        ttl_s: Seconds until it expires.
        now: The time (tests); default ``time.time()``.
        force: Take it even when another holder has it (an annotator who chose the scan by hand).

    Returns:
        Whether ``holder`` now holds it (False: another holder's lease is live).
    """
    t = _now(now)
    with store.transaction() as db:
        row = db.execute("SELECT holder, expires_at FROM scan_leases WHERE scan_id = ?", (int(scan_id),)).fetchone()
        if row is not None and row[0] != holder and row[1] > t and not force:
            return False
        db.execute(
            "INSERT INTO scan_leases (scan_id, holder, expires_at) VALUES (?, ?, ?) "
            "ON CONFLICT (scan_id) DO UPDATE SET holder = excluded.holder, expires_at = excluded.expires_at",
            (int(scan_id), holder, t + ttl_s),
        )
    return True


def claim_first(
    store: LabelStore, candidates: Iterable[int], holder: str, *, ttl_s: float = DEFAULT_TTL_S, now: float | None = None
) -> int | None:
    """Lease the first of ``candidates`` that nobody else holds (one transaction); None if all are held."""
    t = _now(now)
    with store.transaction() as db:
        held = {
            r[0]
            for r in db.execute("SELECT scan_id FROM scan_leases WHERE holder != ? AND expires_at > ?", (holder, t))
        }
        for sid in candidates:
            if int(sid) in held:
                continue
            db.execute(
                "INSERT INTO scan_leases (scan_id, holder, expires_at) VALUES (?, ?, ?) "
                "ON CONFLICT (scan_id) DO UPDATE SET holder = excluded.holder, expires_at = excluded.expires_at",
                (int(sid), holder, t + ttl_s),
            )
            return int(sid)
    return None


def release(store: LabelStore, holder: str, scan_id: int | None = None) -> int:
    """Give up ``holder``'s lease of ``scan_id`` (None: all of them). Returns how many were released."""
    with store.transaction() as db:
        if scan_id is None:
            cur = db.execute("DELETE FROM scan_leases WHERE holder = ?", (holder,))
        else:
            cur = db.execute("DELETE FROM scan_leases WHERE holder = ? AND scan_id = ?", (holder, int(scan_id)))
        return cur.rowcount


def held_by_others(store: LabelStore, holder: str, *, now: float | None = None) -> dict[int, str]:
    """Scans with a live lease of another holder: scan id -> holder."""
    t = _now(now)
    with store.transaction() as db:
        return {
            int(r[0]): r[1]
            for r in db.execute(
                "SELECT scan_id, holder FROM scan_leases WHERE holder != ? AND expires_at > ?", (holder, t)
            )
        }


def holder_of(store: LabelStore, scan_id: int, *, now: float | None = None) -> str | None:
    """Who holds a live lease of the scan, or None."""
    t = _now(now)
    with store.transaction() as db:
        row = db.execute(
            "SELECT holder FROM scan_leases WHERE scan_id = ? AND expires_at > ?", (int(scan_id), t)
        ).fetchone()
    return None if row is None else row[0]


__all__ = ["DEFAULT_TTL_S", "claim", "claim_first", "held_by_others", "holder_of", "release"]
