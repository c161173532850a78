"""Batch throughput on full-resolution synthetic scans: read -> pipeline -> features -> predict -> store.

    .venv/bin/python bench/bench_batch.py [--scans 48] [--workers 1,2] [--scale 1.0] [--data DIR]

Measures, in one run (other engineers share this machine: the load average is recorded at the
start and the end of every part):

- **split** (one process, one thread, the batch's own functions): per scan the content hash, the
  read, every pipeline stage, the model's feature set with its flags, the prediction and the
  parent's writes (cache + store), median over the scans;
- **batch**: ``run_batch`` on a LocalCluster of 1 and of 2 workers (``--workers``), each on a
  fresh copy of the workspace (nothing cached), after a warm-up batch on the same cluster (numba
  kernels loaded, the template read): scans/s from the first task to the last row written, the
  cluster start-up apart;
- **writer**: how fast the one writer can go (the parent's flush of fake results with the real
  CPD vector length: the rate at which the store would saturate), and a re-run over cached scans
  (hash + cache look-up + store write).

The scans are a synthetic line (``synth.line``) at full resolution, generated once into
``--data`` (default ``~/.cache/cpd_viewer/bench_batch``); the model is a small demo workspace's
(gap-plus, trained at scale 0.25). Writes bench/results/batch.json and prints a table.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

# The split runs the workers' code in this process: single-threaded as they are (set before numpy
# loads OpenBLAS; extraction.THREAD_ENV, checked below), or BLAS/OpenMP threads spin on both cores.
_WORKER_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)
for _k in _WORKER_ENV:
    os.environ.setdefault(_k, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _common import git_commit, machine, peak_rss_mib, versions, write_result  # noqa: E402


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def make_data(data: Path, n_scans: int, scale: float, seed: int) -> list[Path]:
    """A line of ceil(n / 4) sleepers at full resolution (first inspection), generated once."""
    import json

    from cpd_viewer.synth import ScannerConfig
    from cpd_viewer.synth.line import LINE_FORMAT, LineSpec, generate_line

    sleepers = -(-n_scans // 4)
    tag = data / f"line-{sleepers}-{scale}-{seed}"
    manifest = tag / "inspection-1" / "manifest.csv"
    info = tag / "line.json"
    if not manifest.is_file() or not info.is_file() or json.loads(info.read_text()).get("format") != LINE_FORMAT:
        print(f"bench: generating {4 * sleepers} full-resolution scans into {tag} (once)", file=sys.stderr)
        generate_line(
            tag,
            LineSpec(sleepers=sleepers, failure_fraction=0.0, inspections=1),
            seed=seed,
            scanner_cfg=ScannerConfig(scale=scale),
            workers=2,
            force=True,
            progress=True,
        )
    return [manifest]


def make_workspace(root: Path) -> Path:
    from cpd_viewer.commands.demo import build_demo
    from cpd_viewer.workspace import TrainingSettings

    if not (root / "demo.json").is_file():
        print(f"bench: training a small gap-plus model workspace in {root} (once)", file=sys.stderr)
        build_demo(
            root,
            fasteners=3,
            labelled=3,
            repeats=1,
            scale=0.25,
            seed=0,
            training=TrainingSettings(n_members=5, cv_folds=3),
            log=lambda m: None,
            progress=False,
        )
    return root


def fresh_copy(model_ws: Path, dest: Path) -> Path:
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(model_ws, dest, ignore=shutil.ignore_patterns("exports", "reports"))
    return dest


def split(ws_dir: Path, items) -> dict:
    """Per-scan times of every step in this process (single-threaded), median over the scans."""
    import json

    from cpd_viewer.config import config_to_dict
    from cpd_viewer.extraction import start_worker
    from cpd_viewer.line.batch import BatchReport, _Done, _Writer
    from cpd_viewer.line.jobs import compute_scan, hash_scan, init_line_worker
    from cpd_viewer.workspace import Workspace

    ws = Workspace.open(ws_dir)
    try:
        start_worker(init_line_worker, (ws.template_dir, json.dumps(config_to_dict(ws.cfg)), ws.model_features))
        from cpd_viewer.line.models import batch_models

        models = batch_models(ws)
        fid = ws.store.put_line_fasteners([(it.fastener_key, it.position) for it in items])
        for iid in {it.inspection for it in items if it.inspection}:
            ws.store.put_inspection(iid)
        rep = BatchReport()
        writer = _Writer(ws, items, fid, rep, models)
        compute_scan(items[0].path, hash_scan(items[0].path).sha256, "auto")  # warm-up: kernels, template
        t: dict[str, list[float]] = {}
        c_start = time.process_time()
        for i, it in enumerate(items):
            t0 = time.perf_counter()
            h = hash_scan(it.path)
            t1 = time.perf_counter()
            c = compute_scan(it.path, h.sha256, it.units)
            t2 = time.perf_counter()
            writer.add(_Done(i, h.sha256, c.entries, computed=True))
            writer.flush()  # one scan per flush: the worst case of the writer
            t3 = time.perf_counter()
            diag = next(e for e in c.entries if e.config_hash == ws.feature_key).diagnostics
            for k, v in (diag.get("timings_ms") or {}).items():
                t.setdefault(k, []).append(float(v))
            t.setdefault("hash", []).append((t1 - t0) * 1e3)
            t.setdefault("compute (task)", []).append((t2 - t1) * 1e3)
            t.setdefault("write + predict (parent, 1 scan per flush)", []).append((t3 - t2) * 1e3)
            t.setdefault("total", []).append((t3 - t0) * 1e3)
        out = {k: round(float(np.median(v)), 2) for k, v in t.items()}
        out["cpu per scan (this process, mean)"] = round((time.process_time() - c_start) / len(items) * 1e3, 2)
        return out
    finally:
        ws.close()


def batch_run(model_ws: Path, items, workers: int, tmp: Path) -> dict:
    from cpd_viewer.line.batch import dask_client, run_batch
    from cpd_viewer.workspace import Workspace

    out: dict = {"workers": workers, "loadavg_start": load()}
    t0 = time.perf_counter()
    with dask_client(None, workers=workers) as client:
        out["cluster_start_s"] = round(time.perf_counter() - t0, 2)
        warm = Workspace.open(fresh_copy(model_ws, tmp / f"warm{workers}"))
        try:  # one scan per worker: the kernels and the template load in each
            run_batch(warm, items[: 2 * workers], client=client)
        finally:
            warm.close()
        ws = Workspace.open(fresh_copy(model_ws, tmp / f"run{workers}"))
        try:
            rep = run_batch(ws, items, client=client)
            again = run_batch(ws, items, client=client)  # everything cached now
        finally:
            ws.close()
    out.update({
        "scans": rep.done, "computed": rep.computed, "failed": rep.failed, "seconds": round(rep.seconds, 3),
        "scans_per_s": round(rep.scans_per_s, 3), "stage_ms_median": rep.stage_ms,
        "worker_seconds": {k: round(v, 3) for k, v in rep.worker_seconds.items()},
        "parent_write_seconds": round(rep.write_seconds, 3), "flushes": rep.flushes,
        "parent_cpu_seconds": round(rep.parent_cpu_seconds, 3),
        "cpu_ms_per_scan": {
            "workers": round(rep.worker_seconds.get("compute_cpu", 0.0) / max(rep.computed, 1) * 1e3, 1),
            "parent": round(rep.parent_cpu_seconds / max(rep.done, 1) * 1e3, 1),
        },
        "cached_rerun": {"seconds": round(again.seconds, 3), "scans_per_s": round(again.scans_per_s, 2),
                         "computed": again.computed},
        "loadavg_end": load(),
    })  # fmt: skip
    return out


def writer_rate(ws_dir: Path, n: int = 2000, group: int = 64) -> dict:
    """The one writer alone: fake results (real vector sizes) flushed in groups, rows/s."""
    from cpd_viewer.extraction import vector_entry
    from cpd_viewer.line.batch import BatchReport, _Done, _Writer
    from cpd_viewer.line.items import LineItem
    from cpd_viewer.store import LinePosition
    from cpd_viewer.workspace import Workspace

    ws = Workspace.open(ws_dir)
    try:
        p = ws.cfg.features.p
        rng = np.random.default_rng(0)
        items = [
            LineItem(str(ws_dir / f"fake{i}.ply"), f"fake-{i}", LinePosition("L", "1", 1 + i * 6e-4, i), "writer-bench")
            for i in range(n)
        ]
        fid = ws.store.put_line_fasteners([(it.fastener_key, it.position) for it in items])
        ws.store.put_inspection("writer-bench")
        from cpd_viewer.line.models import batch_models

        writer = _Writer(ws, items, fid, BatchReport(), batch_models(ws))
        t0 = time.perf_counter()
        for i in range(n):
            sha = f"{i:064x}"
            diag = {"n_points": 1_220_000, "flags": [], "status": {}}
            writer.add(
                _Done(
                    i,
                    sha,
                    [
                        vector_entry(sha, ws.config_hash, rng.normal(size=p).astype(np.float32), diag),
                        vector_entry(sha, ws.feature_key, np.array([0.5], np.float32), diag),
                    ],
                    True,
                )
            )
            if len(writer.pending) >= group:
                writer.flush()
        writer.flush()
        dt = time.perf_counter() - t0
    finally:
        ws.close()
    return {"rows": n, "group": group, "seconds": round(dt, 3), "rows_per_s": round(n / dt, 1), "p": p}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=48)
    ap.add_argument("--workers", default="1,2", help="LocalCluster sizes to measure (comma list)")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=Path.home() / ".cache" / "cpd_viewer" / "bench_batch")
    ap.add_argument("--no-split", action="store_true")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)

    from cpd_viewer.extraction import THREAD_ENV
    from cpd_viewer.line.items import read_items

    assert set(_WORKER_ENV) == set(THREAD_ENV), "bench_batch._WORKER_ENV must list extraction.THREAD_ENV"
    res: dict = {
        "command": "python bench/bench_batch.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "commit": git_commit(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine(),
    }
    args.data.mkdir(parents=True, exist_ok=True)
    manifests = make_data(args.data, args.scans, args.scale, args.seed)
    items = read_items(manifests)[: args.scans]
    model_ws = make_workspace(args.data / "model-ws")
    res["inputs"] = {"scans": len(items), "scale": args.scale, "points_median": None, "feature_set": "gap-plus"}
    import json

    info = json.loads((manifests[0].parent.parent / "line.json").read_text())
    res["inputs"]["points_median"] = int(np.median(list(info["points"].values())))
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as td:
        tmp = Path(td)
        if not args.no_split:
            res["split_loadavg_start"] = load()
            res["split_ms_median"] = split(fresh_copy(model_ws, tmp / "split"), items)
            res["split_loadavg_end"] = load()
        res["batch"] = [batch_run(model_ws, items, int(w), tmp) for w in args.workers.split(",")]
        res["writer"] = writer_rate(fresh_copy(model_ws, tmp / "writer"))
    res["versions"] = versions("numpy", "dask", "distributed", "pyarrow", "open3d", "numba")
    res["peak_rss_mib_parent"] = round(peak_rss_mib(), 1)
    print(
        f"{len(items)} scans ({res['inputs']['points_median']:,} points median), load at start "
        f"{res['machine']['loadavg_at_start']}"
    )
    for k, v in (res.get("split_ms_median") or {}).items():
        print(f"  split {k:<45} {v:9.2f} ms")
    for b in res["batch"]:
        print(
            f"  batch {b['workers']} worker(s): {b['scans_per_s']:.2f} scans/s ({b['seconds']:.1f} s for "
            f"{b['scans']}; cluster start {b['cluster_start_s']:.1f} s; load {b['loadavg_start']} -> "
            f"{b['loadavg_end']}); CPU per scan: workers {b['cpu_ms_per_scan']['workers']:.0f} ms, parent "
            f"{b['cpu_ms_per_scan']['parent']:.0f} ms; cached re-run {b['cached_rerun']['scans_per_s']:.1f} scans/s"
        )
    w = res["writer"]
    print(f"  writer alone: {w['rows_per_s']:.0f} rows/s (groups of {w['group']}, p = {w['p']})")
    if not args.no_write:
        print(f"wrote {write_result('batch', res)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
