"""The one extraction service (``cpd_viewer.extraction.run_jobs``) the workspace and the evaluation share."""

from __future__ import annotations

import os
import threading

import _extraction_jobs as jobs
import pytest

from cpd_viewer.extraction import ExtractionError, run_jobs


def _run(workers: int, items: list[int], **kw):
    results, errors, progress = {}, {}, []
    stats = run_jobs(
        jobs.square,
        items,
        workers=workers,
        init=jobs.init,
        initargs=kw.pop("initargs", (100,)),
        on_result=lambda j, r: results.__setitem__(j, r),
        on_error=lambda j, e: errors.__setitem__(j, e),
        on_progress=progress.append,
        **kw,
    )
    return stats, results, errors, progress


def test_in_process_and_two_workers_give_the_same_results() -> None:
    before = os.environ.get("OMP_NUM_THREADS")
    s1, r1, _, p1 = _run(1, list(range(6)))
    s2, r2, _, p2 = _run(2, list(range(6)))
    assert (s1.workers, s2.workers) == (1, 2) and s1.done == s2.done == 6
    assert (
        {j: v[:2] for j, v in r1.items()}
        == {j: v[:2] for j, v in r2.items()}
        == {j: (j, j * j + 100) for j in range(6)}
    )
    assert sum(p1) == sum(p2) == 12  # every job reported 2
    assert {v[3] for v in r1.values()} == {False} and {v[3] for v in r2.values()} == {True}
    assert {v[2] for v in r2.values()} == {"1"}  # workers are single-threaded ...
    assert os.environ.get("OMP_NUM_THREADS") == before  # ... and the parent's environment is restored


def test_a_failing_job_is_one_error_in_a_worker_and_raises_in_process() -> None:
    stats, results, errors, _ = _run(2, [1, 13, 2])
    assert stats.done == 2 and stats.failed == 1 and sorted(results) == [1, 2]
    assert list(errors) == [13] and "unlucky scan" in str(errors[13])
    with pytest.raises(ValueError, match="unlucky scan"):
        _run(1, [1, 13, 2])


def test_a_failing_start_up_fails_every_job_with_its_message() -> None:
    stats, results, errors, _ = _run(2, [1, 2, 3], initargs=(0, True))
    assert stats.failed == 3 and not results
    assert all("worker start-up failed: RuntimeError: no template here" in str(e) for e in errors.values())
    with pytest.raises(ExtractionError, match="no template here"):
        _run(1, [1, 2], initargs=(0, True))


def test_cancel_leaves_the_jobs_not_started() -> None:
    cancel = threading.Event()
    cancel.set()
    stats, results, _, _ = _run(1, [1, 2, 3], cancel=cancel)
    assert (stats.done, stats.cancelled) == (0, 3) and not results
    stats, results, _, _ = _run(2, list(range(40)), cancel=cancel)
    assert stats.done + stats.cancelled + stats.failed == 40 and stats.cancelled > 0
    assert run_jobs(jobs.square, [], workers=2).workers == 0


def test_overlapping_pools_restore_the_environment() -> None:
    from cpd_viewer.extraction import THREAD_ENV, single_threaded_children

    before = {k: os.environ.get(k) for k in THREAD_ENV}
    a, b = single_threaded_children(), single_threaded_children()  # two threads' pools, interleaved
    a.__enter__()
    b.__enter__()
    a.__exit__(None, None, None)
    assert os.environ["OMP_NUM_THREADS"] == "1"  # b still spawns workers
    b.__exit__(None, None, None)
    assert {k: os.environ.get(k) for k in THREAD_ENV} == before  # nothing leaked
