"""Durability and concurrency: threads, processes, a writer killed with SIGKILL."""

from __future__ import annotations

import os
import pickle
import random
import signal
import sqlite3
import threading
from itertools import pairwise
from pathlib import Path

import pytest

from cpd_viewer.errors import StoreError
from cpd_viewer.store import ANGLES_DEG, FeatureCache, LabelStore
from cpd_viewer.store.schema import SCHEMA_VERSION

from ._util import CFG, sha

N = 200  # labels per writer


def _scans(store: LabelStore, n: int = 10) -> list[int]:
    return store.add_scans({"path": f"s{i}.pcd", "sha256": sha(i)} for i in range(n))


def _check_all_present(path: Path, expected: dict[int, str]) -> None:
    """Every reported event id is in the file with the note its writer gave it."""
    conn = sqlite3.connect(path)
    got = dict(conn.execute("SELECT id, note FROM label_events WHERE kind = 'label'").fetchall())
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    conn.close()
    missing = {i: n for i, n in expected.items() if got.get(i) != n}
    assert not missing, f"{len(missing)} committed labels lost or changed, e.g. {list(missing.items())[:3]}"


def _interleavings(path: Path) -> int:
    conn = sqlite3.connect(path)
    who = [r[0] for r in conn.execute("SELECT annotator FROM label_events ORDER BY id")]
    conn.close()
    return sum(a != b for a, b in pairwise(who))


@pytest.mark.parametrize("shared_connection", [True, False], ids=["one-store", "two-stores"])
def test_two_threads_label_interleaved(tmp_path: Path, shared_connection: bool) -> None:
    path = tmp_path / "cpd_viewer.sqlite"
    first = LabelStore(path)
    scan_ids = _scans(first)
    stores = [first, first if shared_connection else LabelStore(path)]
    reported: dict[int, str] = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(2)
    lock = threading.Lock()

    def annotate(k: int) -> None:
        try:
            barrier.wait()
            rng = random.Random(k)
            for i in range(N):
                note = f"t{k}:{i}"
                event = stores[k].add_label(rng.choice(scan_ids), rng.choice(ANGLES_DEG), "tighten", f"t{k}", CFG,
                                            note=note)  # fmt: skip
                with lock:
                    reported[event] = note
                if i % 50 == 0:
                    stores[k].counts()  # readers in between, as the browser refreshes its counters
        except BaseException as err:  # noqa: BLE001 - re-raised in the main thread
            errors.append(err)

    threads = [threading.Thread(target=annotate, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(reported) == 2 * N
    _check_all_present(path, reported)
    assert first.counts().labelled == len(scan_ids)
    assert sum(len(first.label_history(s)) for s in scan_ids) == 2 * N
    for s in set(stores):
        s.close()


def test_two_processes_label_interleaved(tmp_path: Path, child) -> None:
    path = tmp_path / "cpd_viewer.sqlite"
    with LabelStore(path) as store:
        scan_ids = ",".join(map(str, _scans(store)))
    a, b = child("label", path, scan_ids, N, "alice"), child("label", path, scan_ids, N, "bob")
    a.go()
    b.go()
    events_a, events_b = a.finish(), b.finish()  # finish() asserts exit 0 and no "locked" in stderr
    assert len(events_a) == len(events_b) == N
    expected = {int(e): f"alice:{i}" for i, e in enumerate(events_a)} | {
        int(e): f"bob:{i}" for i, e in enumerate(events_b)}  # fmt: skip
    assert len(expected) == 2 * N  # no id given twice
    _check_all_present(path, expected)
    assert _interleavings(path) > 10  # they really wrote at the same time
    with LabelStore(path) as store:
        assert sum(len(store.label_history(s)) for s in range(1, 11)) == 2 * N


def test_concurrent_first_open_migrates_once(tmp_path: Path, child) -> None:
    path = tmp_path / "fresh.sqlite"  # does not exist yet: each child creates and migrates it
    children = [child("open", path) for _ in range(3)]
    for c in children:
        c.go()
    assert [c.finish() for c in children] == [[str(SCHEMA_VERSION)]] * 3
    with LabelStore(path) as store:
        assert store.schema_version == SCHEMA_VERSION and store.integrity_check() == "ok"


@pytest.mark.slow
def test_sigkill_mid_write_loses_nothing_committed(tmp_path: Path, child) -> None:
    path = tmp_path / "cpd_viewer.sqlite"
    LabelStore(path).close()
    rng = random.Random(7)
    committed: dict[int, list[int]] = {}  # scan id -> its three label event ids
    for round_ in range(3):
        c = child("loop", path, round_)
        c.go()
        for _ in range(rng.randint(20, 60)):  # let it commit a few dozen transactions
            scan_id, *events = map(int, c.readline().split())
            committed[scan_id] = events
        assert c.proc.poll() is None  # still writing when killed
        os.kill(c.proc.pid, signal.SIGKILL)
        c.proc.wait()
        assert c.proc.returncode == -signal.SIGKILL
        for line in c.proc.stdout.read().splitlines():  # reported after commit, before the kill
            scan_id, *events = map(int, line.split())
            committed[scan_id] = events

        with LabelStore(path) as store:  # re-open after the crash: WAL recovery
            assert store.integrity_check() == "ok"
            for scan_id, events in committed.items():
                history = store.label_history(scan_id)
                assert [e.id for e in history] == events
                assert set(store.current_flags(scan_id)) == {"unsure"}
            # atomicity: a transaction cut by the kill left no part of itself
            conn = store._db.conn
            partial = conn.execute(
                """SELECT s.id FROM scans s WHERE s.source = 'loop'
                   AND (SELECT count(*) FROM label_events e WHERE e.scan_id = s.id) != 3"""
            ).fetchall()
            assert partial == []
            n_bulk = conn.execute("SELECT count(*) FROM scans WHERE path LIKE 'bulk/%'").fetchone()[0]
            assert n_bulk % 300 == 0
    assert len(committed) >= 60


def test_a_connection_does_not_cross_fork(small) -> None:
    pid = os.fork()
    if pid == 0:  # the child: using the parent's connection must fail cleanly, not corrupt the file
        try:
            small.store.add_label(small.s[4], 90, "tighten", "child", CFG)
        except StoreError as err:
            os._exit(0 if "open it again in each worker" in str(err) else 2)
        except BaseException:  # noqa: BLE001
            os._exit(3)
        os._exit(1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert small.store.current_label(small.s[4]) is None
    assert small.store.integrity_check() == "ok"


def test_stores_pickle_by_path(small, tmp_path: Path) -> None:
    copy = pickle.loads(pickle.dumps(small.store))
    assert copy.path == small.store.path and copy.counts() == small.store.counts()
    copy.close()
    cache = FeatureCache(tmp_path / "features")
    cache.put(sha(1), CFG, [1.0, 2.0])
    again = pickle.loads(pickle.dumps(cache))
    assert again.get(sha(1), CFG).features.tolist() == [1.0, 2.0]
    again.close()
    cache.close()
