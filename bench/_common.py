"""Shared bench helpers: machine/version facts, medians, atomic JSON output."""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict[str, Any]:
    """``cpd_viewer.provenance.machine_info`` with the load average named as measured: at the start."""
    from cpd_viewer.provenance import machine_info

    m = machine_info()
    m["loadavg_at_start"] = m.pop("loadavg")
    return m


def versions(*names: str) -> dict[str, str]:
    out = {}
    for n in names:
        try:
            mod = __import__(n)
            out[n] = getattr(mod, "__version__", "?")
        except ImportError:
            out[n] = "not installed"
    return out


def git_commit() -> str:
    from cpd_viewer.provenance import git_info

    return str(git_info(Path(__file__).parent)["commit"])[:12]


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timeit(fn: Callable[[], Any], repeats: int) -> dict[str, float]:
    """Run ``fn`` ``repeats`` times; median/min/max wall seconds."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {
        "median_s": float(np.median(ts)),
        "min_s": float(np.min(ts)),
        "max_s": float(np.max(ts)),
        "repeats": repeats,
    }


def write_result(name: str, data: dict[str, Any]) -> Path:
    from cpd_viewer.atomic import write_json

    return write_json(RESULTS / f"{name}.json", data, indent=1)
