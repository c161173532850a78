"""``cpd-viewer batch WORKSPACE [SCANS...]``: every scan through the pipeline and the active model.

On dask.distributed: a LocalCluster of ``--workers`` single-threaded processes by default, or an
existing scheduler (``--scheduler tcp://host:8786``, workers on many machines reading the scans
at the same paths). SCANS are scan files, folders and manifests (CSV with a ``scan`` column and
the position on the line: line, track, km, sleeper, side, position, fastener_id, inspection,
inspected_at, reference); without SCANS the workspace's recorded inspections (or all its scans)
are run again, e.g. after a new model. Resumable: a killed run restarts where it stopped and
computes nothing twice (scans are identified by content; the feature cache and the store are
the truth). Failures are recorded with their stage. Results go to the store (estimates with
model version, uncertainty and flags; the app's predictions) and to CSV and Parquet files
(``--out``, default WORKSPACE/exports/batch).
"""

from __future__ import annotations

import argparse
import sys
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "batch",
        help="run many scans (a line inspection) through the pipeline and the model on dask.distributed",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
    )
    p.add_argument("workspace", metavar="WORKSPACE", help="workspace directory (its model, config and store)")
    p.add_argument(
        "scans",
        nargs="*",
        metavar="SCANS",
        help="scan files, folders or manifest CSVs (default: the workspace's recorded inspections)",
    )
    p.add_argument("--inspection", metavar="ID", help="inspection id of scans without one (with no SCANS: run only it)")
    p.add_argument("--inspected-at", metavar="TIME", help="inspection time (ISO 8601) of scans without one")
    p.add_argument("--units", default="auto", help="units of scans without a units column (default auto)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing dask scheduler (default: a LocalCluster)")
    p.add_argument(
        "--workers", type=int, default=None, metavar="N", help="LocalCluster worker processes (default: one per core)"
    )
    p.add_argument(
        "--out", metavar="DIR", help="where the CSV and Parquet results go (default WORKSPACE/exports/batch)"
    )
    p.add_argument("--no-export", action="store_true", help="store results only, no CSV/Parquet files")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cpd_viewer.line.batch import BatchError, run_batch
    from cpd_viewer.line.export import batch_records, write_tables
    from cpd_viewer.line.items import read_items, workspace_items
    from cpd_viewer.workspace import Workspace

    if args.workers is not None and args.workers < 1:
        raise BatchError(f"--workers must be >= 1, got {args.workers}")
    ws = Workspace.open(args.workspace)
    try:
        if args.scans:
            items = read_items(args.scans, inspection=args.inspection, inspected_at=args.inspected_at, units=args.units)
        else:
            items = workspace_items(ws.store, args.inspection)
        if args.scheduler and args.workers:
            print(f"batch: --workers is ignored with --scheduler {args.scheduler}", file=sys.stderr)

        from tqdm import tqdm

        bar = tqdm(total=len(items), desc="batch", unit="scan", file=sys.stderr, disable=args.no_progress)

        def started(rep) -> None:
            where = args.scheduler or f"LocalCluster of {rep.workers} worker(s)"
            link = rep.dashboard or "unavailable (the dask dashboard needs bokeh >= 3.1)"
            bar.write(
                f"batch: {len(items)} scans on {where}; model v{rep.model_version} ({rep.feature_set}); "
                f"dashboard: {link}",
                file=sys.stderr,
            )

        def progress(done: int, total: int) -> None:
            bar.n = done
            bar.refresh()

        try:
            rep = run_batch(
                ws, items, scheduler=args.scheduler, workers=args.workers, progress=progress, on_start=started
            )
        finally:
            bar.close()
        print(f"batch: {rep.summary()}")
        if rep.failed:
            shown = [r for r in rep.rows if r.failed_stage is not None][:5]
            for r in shown:
                msg = r.message or ""
                print(
                    f"  failed at {r.failed_stage}: {msg if msg.startswith(r.item.path) else r.item.path + ': ' + msg}"
                )
            if rep.failed > len(shown):
                print(f"  ... {rep.failed - len(shown)} more (see the exported tables)")
        if not args.no_export and rep.rows:
            out = Path(args.out) if args.out else ws.root / "exports" / "batch"
            groups: dict[str, list] = {}
            stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
            for r in rep.rows:
                groups.setdefault(r.item.inspection or f"scans-{stamp}", []).append(r)
            for name, rows in groups.items():
                safe = "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in name)
                paths = write_tables(out / safe, batch_records(rows))
                print(f"batch: {len(rows)} rows -> {', '.join(str(p) for p in paths)}")
    finally:
        ws.close()
    return 0
