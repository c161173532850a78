"""Child process for the store's multi-process tests (run as a script, never imported by pytest).

Every command prints ``ready``, waits for a line on stdin (a start barrier, so that two children
really run at the same time) and reports what it committed on stdout, one line per transaction,
written only AFTER the commit returned.

    _worker.py label DB SCAN_IDS N ANNOTATOR   N labels cycling over SCAN_IDS (comma-separated)
    _worker.py loop DB TAG                     write transactions forever (the SIGKILL target)
    _worker.py cache ROOT CFG FIRST N          N feature-cache puts (every 7th a failure)
    _worker.py open DB                         open (create, migrate) the store after the barrier
"""

from __future__ import annotations

import hashlib
import sys
import time

import numpy as np

from cpd_viewer.store import ANGLES_DEG, FeatureCache, LabelStore


def report(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def key(i: int) -> str:
    return hashlib.sha256(f"scan{i}".encode()).hexdigest()


def vector(i: int, p: int = 64) -> np.ndarray:
    return np.random.default_rng(i).standard_normal(p).astype(np.float32)


def label(db: str, scan_ids: str, n: str, annotator: str) -> None:
    ids = [int(s) for s in scan_ids.split(",")]
    store = LabelStore(db)
    report("ready")
    sys.stdin.readline()
    for i in range(int(n)):
        event = store.add_label(
            ids[i % len(ids)], ANGLES_DEG[i % 7], "tighten" if i % 2 else "loosen", annotator, "cfg",
            note=f"{annotator}:{i}",
        )  # fmt: skip
        report(str(event))
        time.sleep(0.001)  # a (very fast) human: lets the other process in between
    store.close()


def loop(db: str, tag: str) -> None:
    store = LabelStore(db)
    report("ready")
    sys.stdin.readline()
    i = 0
    while True:
        # One transaction: a scan, three labels and a flag; every 10th also a 300-scan import,
        # so that the kill often lands inside a long transaction.
        with store.transaction():
            scan_id = store.add_scan(
                f"loop/{tag}/{i}.pcd", hashlib.sha256(f"loop{tag}.{i}".encode()).hexdigest(), source="loop"
            )
            events = [store.add_label(scan_id, a, "tighten", "loop", "cfg") for a in (0, 90, 180)]
            store.add_flag(scan_id, "unsure", "loop")
            if i % 10 == 0:
                store.add_scans(
                    {
                        "path": f"bulk/{tag}/{i}/{j}.pcd",
                        "sha256": hashlib.sha256(f"bulk{tag}.{i}.{j}".encode()).hexdigest(),
                    }
                    for j in range(300)
                )
        report(f"{scan_id} {' '.join(map(str, events))}")
        i += 1


def open_store(db: str) -> None:
    report("ready")
    sys.stdin.readline()
    with LabelStore(db) as store:
        report(str(store.schema_version))


def cache(root: str, cfg: str, first: str, n: str) -> None:
    c = FeatureCache(root)
    report("ready")
    sys.stdin.readline()
    for i in range(int(first), int(first) + int(n)):
        if i % 7 == 0:
            c.put_failure(key(i), cfg, "crop", f"too few rod points in scan{i}")
        else:
            c.put(key(i), cfg, vector(i), {"i": i})
        report(str(i))
    c.close()


if __name__ == "__main__":
    {"label": label, "loop": loop, "cache": cache, "open": open_store}[sys.argv[1]](*sys.argv[2:])
