"""``cpd-viewer demo --workspace DIR``: build a synthetic demo workspace once, then serve it.

The demo: a few synthetic WJ-8 fasteners through the paper's 14-state protocol (tighten 0..270,
loosen 270..0) at a reduced camera resolution, most fasteners labelled from the synthetic truth
(annotator 'synthetic-truth'), the rest left for you to label, features cached and a model trained
on the default feature set (gap-plus: the middle arch's gap to the insulation block with the bar
radius measured from each scan; ``--features cpd`` for the paper's vector), so suggestions, the
uncertainty queue and retraining work at once. The build prints the model's fastener-grouped
cross-validated RMSE. A finished demo is marked by DIR/demo.json and reused; an interrupted build
is started again.

The demo uses the default pipeline config (recorded in DIR/workspace.json): the 'features'
registration registers every demo scan, the deepest states included (the 1.5 mm inlier-RMSE
limit earlier demos needed for ICP is gone).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from cpd_viewer.commands.serve import add_server_options

DEMO_OVERRIDES: tuple[str, ...] = ()
"""Pipeline config changes of the demo workspace (``SECTION.FIELD=VALUE``; none: the default)."""
MARKER = "demo.json"
BUILDING = "demo.building"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo",
        help="build a synthetic demo workspace (once) and serve it",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--workspace", default="demo_workspace", help="demo directory (default demo_workspace)")
    add_server_options(p)
    p.add_argument("--fasteners", type=int, default=5, help="synthetic fasteners (default 5)")
    p.add_argument("--labelled", type=int, default=3, help="fasteners labelled from the truth (default 3)")
    p.add_argument("--repeats", type=int, default=1, help="scans per state and direction (default 1)")
    p.add_argument("--scale", type=float, default=0.5, help="camera resolution factor (default 0.5: 640 x 512)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--features",
        default="gap-plus",
        metavar="NAME",
        help="the model's feature set: gap-plus (default), cpd (the paper's) or cpd-plus",
    )
    p.add_argument(
        "--line",
        type=int,
        default=8,
        metavar="SLEEPERS",
        help="also a short synthetic line of SLEEPERS x 4 fasteners in two inspections, run through the "
        "model by cpd-viewer batch (the Line tab and the report; default 8, 0: none)",
    )
    p.add_argument("--rebuild", action="store_true", help="delete a previous demo in the directory and build again")
    p.add_argument("--no-serve", action="store_true", help="only build the workspace")
    p.set_defaults(func=run)


def _log(msg: str) -> None:
    print(f"demo: {msg}", file=sys.stderr, flush=True)


def is_demo(root: Path) -> bool:
    return (root / MARKER).is_file()


def build_demo(
    root: str | Path,
    *,
    fasteners: int = 5,
    labelled: int = 3,
    repeats: int = 1,
    scale: float = 0.5,
    seed: int = 0,
    workers: int = 2,
    cfg=None,
    template: str | None = None,
    training=None,
    features: str = "gap-plus",
    log=_log,
    progress: bool = True,
    line_sleepers: int = 0,
) -> Path:
    """Build the demo workspace in ``root`` (which must be empty, absent, or an unfinished demo).

    ``line_sleepers`` > 0 adds a synthetic line (``synth.line``: that many sleepers x 4
    fasteners, two inspections) run through the trained model by the batch (``line.batch``), with
    the report of the second inspection in ``root/reports``.
    """
    from cpd_viewer.atomic import write_json
    from cpd_viewer.errors import CpdError
    from cpd_viewer.synth import ScannerConfig
    from cpd_viewer.synth.dataset import generate
    from cpd_viewer.workspace import Workspace

    rootp = Path(root)
    if rootp.exists() and any(rootp.iterdir()) and not (rootp / BUILDING).exists() and not is_demo(rootp):
        raise CpdError(f"{rootp}: not empty and not a cpd_viewer demo; choose another --workspace")
    if rootp.exists() and ((rootp / BUILDING).exists() or is_demo(rootp)):
        shutil.rmtree(rootp)
    rootp.mkdir(parents=True)
    (rootp / BUILDING).write_text("a demo build started here; it is restarted when found\n")
    t0 = time.perf_counter()
    if cfg is None:
        from cpd_viewer.config import PipelineConfig, override

        cfg = override(PipelineConfig(), DEMO_OVERRIDES)
    ws = Workspace.init(rootp, template=template, cfg=cfg, training=training, features=features)
    ws.template  # noqa: B018 - fail early on a missing template
    n = fasteners * 14 * repeats
    log(f"scanning {fasteners} synthetic fasteners x 14 states x {repeats} (scale {scale}): {n} scans")
    synth_dir = ws.scans_dir / "synthetic"
    manifest = generate(
        synth_dir,
        n_fasteners=fasteners,
        repeats=repeats,
        seed=seed,
        scanner_cfg=ScannerConfig(scale=scale),
        workers=workers,
        progress=progress,
    )
    labelled_ids = {str(f) for f in range(min(labelled, fasteners))}
    res = ws.import_manifest(manifest, copy=False, label=lambda row: str(row.get("fastener_id")) in labelled_ids)
    log(f"imported: {res.summary()}")
    for e in res.errors[:5]:
        log(f"  {e}")

    def bar(done: int, total: int) -> None:
        if not progress:
            return
        print(f"\rdemo: features {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    rep = ws.compute_features(progress=bar, workers=workers)
    stages = ", ".join(f"{n} at {st}" for st, n in sorted(rep.failed_stages.items()))
    log(
        f"features ({ws.model_features}): {rep.computed} computed, {rep.failed} failed"
        + (f" ({stages})" if stages else "")
    )
    last = [0.0]

    def prog(p) -> None:
        if not progress:
            return
        if time.monotonic() - last[0] > 2.0 or p.phase == "done":
            last[0] = time.monotonic()
            print(
                f"\rdemo: training {100 * p.fraction:3.0f}% {p.message:<48}",
                end="" if p.phase != "done" else "\n",
                file=sys.stderr,
                flush=True,
            )

    cv_info = None
    try:
        rr = ws.retrain(progress=prog)
        cv = rr.metrics.get("cv") or {}
        cv_info = {k: cv.get(k) for k in ("rmse_deg", "rmse_states", "rmse_mm")}
        log(
            f"model v{rr.version} ({ws.model_features}): fastener-grouped CV RMSE "
            f"{cv.get('rmse_deg', float('nan')):.1f} deg "
            f"({cv.get('rmse_states', float('nan')):.3f} states, {cv.get('rmse_mm', float('nan')):.3f} mm) on "
            f"{rr.n_labels} labels, {rr.metrics.get('n_fasteners')} fasteners, {rr.metrics.get('cv_folds')} folds"
        )
    except CpdError as err:
        log(f"no model trained ({err}); retrain in the app once scans are labelled")
    line_info = None
    if line_sleepers > 0 and cv_info is not None:
        line_info = _build_line(
            ws, sleepers=line_sleepers, scale=scale, seed=seed, workers=workers, log=log, progress=progress
        )
    c = ws.store.counts()
    info = {
        "fasteners": fasteners,
        "labelled_fasteners": sorted(labelled_ids),
        "repeats": repeats,
        "scale": scale,
        "seed": seed,
        "scans": c.total,
        "labelled": c.labelled,
        "feature_set": ws.model_features,
        "feature_failures": rep.failed,
        "cv": cv_info,
        "line": line_info,
        "build_seconds": round(time.perf_counter() - t0, 1),
    }
    write_json(rootp / MARKER, info, indent=2)
    (rootp / BUILDING).unlink(missing_ok=True)
    ws.close()
    log(f"built in {info['build_seconds']:.0f} s: {c.total} scans, {c.labelled} labelled")
    return rootp


def _build_line(ws, *, sleepers: int, scale: float, seed: int, workers: int, log, progress: bool) -> dict:
    """The demo's short line: synthesised into scans/line, both inspections batched, reported."""
    from cpd_viewer.line.batch import run_batch
    from cpd_viewer.line.items import read_items
    from cpd_viewer.line.report import write_report
    from cpd_viewer.synth import ScannerConfig
    from cpd_viewer.synth.line import LineSpec, generate_line

    log(f"scanning a line of {sleepers} sleepers x 4 fasteners in two inspections (scale {scale})")
    manifests = generate_line(
        ws.scans_dir / "line",
        LineSpec(sleepers=sleepers),
        seed=seed,
        scanner_cfg=ScannerConfig(scale=scale),
        workers=workers,
        progress=progress,
    )
    out: dict = {"sleepers": sleepers, "inspections": []}
    for m in manifests:
        rep = run_batch(ws, read_items([m]), workers=workers)
        log(f"batch {m.parent.name}: {rep.summary()}")
        out["inspections"].append({"id": m.parent.name, "scans": rep.done, "failed": rep.failed})
    last = ws.store.list_inspections()[-1].id
    files = write_report(ws.store, last, ws.root / "reports" / last, title=f"demo line: inspection {last}")
    log(f"report: {files.maintenance} fasteners to act on, {files.out_dir / 'index.html'}")
    out["report"] = str((files.out_dir / "index.html").relative_to(ws.root))
    return out


def run(args: argparse.Namespace) -> int:
    root = Path(args.workspace)
    if args.rebuild or not is_demo(root):
        build_demo(
            root,
            fasteners=args.fasteners,
            labelled=args.labelled,
            repeats=args.repeats,
            scale=args.scale,
            seed=args.seed,
            features=args.features,
            line_sleepers=getattr(args, "line", 0) or 0,
        )
    else:
        _log(f"using the demo in {root} (--rebuild to make a new one)")
    if args.no_serve:
        return 0
    from cpd_viewer.commands.serve import serve_from_args

    serve_from_args(str(root), args)
    return 0
