"""Worker processes keep scan-sized buffers on the heap (``extraction.tune_malloc``), also inside a
dask worker (whose nanny would start it with ``MALLOC_TRIM_THRESHOLD_=65536``); the batch's
LocalCluster runs single-threaded workers on one malloc arena, without dask's statistical profiler
or memory monitor."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

glibc = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt/mallinfo2 are glibc's")

_PROBE = r"""
import ctypes, json, sys
import numpy as np

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2

def mapped_for(nbytes):
    before = libc.mallinfo2().hblkhd
    a = np.ones(nbytes // 8)
    during = libc.mallinfo2().hblkhd
    del a
    return during - before

out = {"untuned": mapped_for(20 * 2**20)}
if sys.argv[1] == "tune":
    from cpd_viewer.extraction import tune_malloc
    out["tuned_ok"] = tune_malloc()
    out["tuned"] = mapped_for(20 * 2**20)
print(json.dumps(out))
"""


def _probe(mode: str) -> dict:
    env = dict(os.environ, MALLOC_TRIM_THRESHOLD_="65536", PYTHONPATH=str(REPO))  # as dask's nanny starts a worker
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, mode], env=env, cwd=REPO, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


@glibc
def test_tune_malloc_keeps_a_scan_sized_array_off_mmap():
    got = _probe("tune")
    # dask's setting: a 20 MB array is mapped on allocation (and unmapped, its pages lost, on free)
    assert got["untuned"] >= 20 * 2**20
    # tuned: it comes from the heap, whose freed pages the next scan reuses
    assert got["tuned_ok"] is True and got["tuned"] == 0


@glibc
def test_dask_workers_of_a_batch_are_tuned_single_threaded_and_not_profiled():
    from cpd_viewer.config import PipelineConfig, config_to_dict
    from cpd_viewer.line.batch import dask_client
    from cpd_viewer.line.jobs import LineWorkerPlugin

    def probe(dask_worker) -> dict:
        import ctypes

        import dask
        import numpy as np

        from cpd_viewer.extraction import worker_state

        class MallInfo2(ctypes.Structure):
            _fields_ = [
                (n, ctypes.c_size_t)
                for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks")
                + ("fordblks", "keepcost")
            ]

        libc = ctypes.CDLL(None)
        libc.mallinfo2.restype = MallInfo2
        before = libc.mallinfo2().hblkhd
        a = np.ones(20 * 2**20 // 8)
        mapped = libc.mallinfo2().hblkhd - before
        del a
        return {
            "mapped": int(mapped),
            "set_up": "template" in worker_state(),
            "profile": bool(dask.config.get("distributed.worker.profile.enabled")),
            "callbacks": sorted(dask_worker.periodic_callbacks),
            "arena_env": os.environ.get("MALLOC_ARENA_MAX"),
            "omp": os.environ.get("OMP_NUM_THREADS"),
        }

    def on_task_thread() -> int:
        """Bytes a 20 MB array takes from the main heap when allocated on the task thread."""
        import ctypes

        import numpy as np

        class MallInfo2(ctypes.Structure):
            _fields_ = [
                (n, ctypes.c_size_t)
                for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks")
                + ("fordblks", "keepcost")
            ]

        libc = ctypes.CDLL(None)
        libc.mallinfo2.restype = MallInfo2  # the main arena's figures
        before = libc.mallinfo2().uordblks
        a = np.ones(20 * 2**20 // 8)
        used = libc.mallinfo2().uordblks - before
        del a
        return int(used)

    with dask_client(None, workers=1) as client:
        client.register_plugin(LineWorkerPlugin(None, json.dumps(config_to_dict(PipelineConfig())), "gap-plus"))
        (got,) = client.run(probe).values()
        main_heap = client.submit(on_task_thread, pure=False).result()
    assert main_heap >= 20 * 2**20  # not a thread arena of its own (unmapped again at every free)
    assert got["set_up"] and got["omp"] == "1"
    assert got["arena_env"] == "1"  # the task thread allocates from the main heap ...
    assert got["mapped"] == 0  # ... which the worker's set-up tuned
    assert got["profile"] is False
    assert "memory_monitor" not in got["callbacks"] and "heartbeat" in got["callbacks"]


def test_a_worker_set_up_for_the_same_batch_keeps_its_template(tmp_path):
    """Every batch registers the plugin again; a worker set up for the same config, feature set
    and template files keeps its state (the template, what is cached per template), others are
    set up anew (a mark left in the worker's state survives only the former)."""
    import shutil

    from cpd_viewer.config import PipelineConfig, config_to_dict
    from cpd_viewer.line.batch import dask_client
    from cpd_viewer.line.jobs import LineWorkerPlugin
    from cpd_viewer.template import DEFAULT_TEMPLATE_DIR

    tpl = tmp_path / "tpl"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, tpl)
    cfg = json.dumps(config_to_dict(PipelineConfig()))

    def mark() -> None:
        from cpd_viewer.extraction import worker_state

        worker_state()["test-mark"] = True

    def kept() -> bool:
        from cpd_viewer.extraction import worker_state

        return "test-mark" in worker_state() and "template" in worker_state()

    def register_again(client, feature_set: str) -> bool:
        client.run(mark)
        client.register_plugin(LineWorkerPlugin(str(tpl), cfg, feature_set), name=LineWorkerPlugin.name)
        (got,) = client.run(kept).values()
        return got

    with dask_client(None, workers=1) as client:
        client.register_plugin(LineWorkerPlugin(str(tpl), cfg, "gap-plus"), name=LineWorkerPlugin.name)
        assert register_again(client, "gap-plus")  # the same batch config: kept
        assert not register_again(client, "cpd")  # another feature set: set up anew
        assert register_again(client, "cpd")
        template_json = tpl / "template.json"
        template_json.write_text(template_json.read_text() + "\n")  # the template's files changed
        assert not register_again(client, "cpd")
        assert register_again(client, "cpd")
