"""Job functions for tests/test_extraction.py: importable by name in spawned worker processes."""

from __future__ import annotations

import os

from cpd_viewer.extraction import in_worker_process, report_progress, worker_state


def init(offset: int, fail: bool = False) -> None:
    if fail:
        raise RuntimeError("no template here")
    worker_state()["offset"] = offset


def square(job: int) -> tuple[int, int, str | None, bool]:
    if job == 13:
        raise ValueError("unlucky scan")
    report_progress(2)
    return job, job * job + worker_state()["offset"], os.environ.get("OMP_NUM_THREADS"), in_worker_process()
