"""``cpd-viewer sweep DATASET|--synth NxR [--p 2000,4000,7000] [--k 6,16,32]``: CPD RMSE per
(p, k) cell on the same fastener-grouped holdout splits (the paper's Table 3), as a table and a
heat map.

Features come through the same cache as ``evaluate``: one pipeline run per scan and k (a new k
needs new normals), and every p is resampled from the cached sorted distance profile, so a p
never costs a pipeline run. ``evaluate --prefetch-k 6,32`` fills the cache for a later sweep.
"""

from __future__ import annotations

import argparse
import sys

from cpd_viewer.commands.evaluate import (
    SYNTH_SET,
    add_dataset_options,
    add_protocol_options,
    command_line,
    open_from_args,
    settings_from_args,
)
from cpd_viewer.commands.options import (
    add_pipeline_options,
    field_values,
    pipeline_config_from_args,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="CPD RMSE over a (p, k) grid (the paper's Table 3), table + heat map",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataset_options(p)
    p.add_argument("--p", default="2000,4000,7000", help="feature lengths, features.p (default 2000,4000,7000)")
    p.add_argument("--k", default="6,16,32", help="normals neighbours, normals.k (default 6,16,32)")
    add_protocol_options(p, split=False)
    p.add_argument("--json", dest="json_out", metavar="OUT", help="write the grid as JSON")
    p.add_argument("--report", metavar="DIR", help="write sweep.md and sweep_heatmap.png to DIR")
    p.add_argument("--from-json", metavar="JSON", help="no computation: print and redraw from a saved --json")
    add_pipeline_options(p, shortcuts=False, extra_sections=(SYNTH_SET,))
    p.set_defaults(func=run)


def format_grid(result: dict) -> str:
    """The printed grid: rows k, columns p, mean +- std (states)."""
    ps, ks = result["grid"]["p"], result["grid"]["k"]
    paper = result.get("paper_table3_rmse_states", {})
    corner = "k \\ p"
    L = [
        "CPD RMSE (states), mean +- std over repetitions [paper Table 3]:",
        f"{corner:<8}" + "".join(f"{p:>26}" for p in ps),
    ]
    for k in ks:
        row = f"{k:<8}"
        for p in ps:
            c = result["cells"][f"{p},{k}"]["rmse_states"]
            pp = paper.get(f"{p},{k}")
            cell = "n/a" if c["mean"] is None else f"{c['mean']:.4f} +- {c['std']:.4f}"
            row += f"{cell + (f' [{pp:.4f}]' if pp is not None else ''):>26}"
        L.append(row)
    return "\n".join(L)


def run(args: argparse.Namespace) -> int:
    from cpd_viewer.evaluation.run import sweep_dataset, write_json

    if args.from_json:
        import json
        from pathlib import Path

        from cpd_viewer.evaluation.datasets import DatasetError

        try:
            result = json.loads(Path(args.from_json).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise DatasetError(f"{args.from_json}: cannot read ({err})") from err
        if result.get("format") != "cpd_viewer.sweep/1":
            raise DatasetError(f"{args.from_json}: not a sweep result (format {result.get('format')!r})")
        print(format_grid(result))
        if args.report:
            from cpd_viewer.evaluation.report import write_sweep_report

            print(f"wrote     {write_sweep_report(result, args.report)} (+ heat map)")
        return 0
    args.k_list = field_values(args.k, "--k", "normals.k")
    args.p_list = field_values(args.p, "--p", "features.p")
    cfg = pipeline_config_from_args(args)
    ds, cache, template = open_from_args(args)
    proto, settings = settings_from_args(args)
    desc = ds.describe()
    print(f"dataset   {desc['kind']}: {desc['n_scans']} scans of {desc['n_fasteners']} fasteners")
    print(f"cache     {cache.root}")
    print(
        f"grid      p {args.p_list} x k {args.k_list}; holdout {proto.n_test_fasteners} test fasteners x "
        f"{proto.repetitions}"
    )
    sys.stdout.flush()
    result = sweep_dataset(
        ds,
        cache=cache,
        ps=args.p_list,
        ks=args.k_list,
        cfg=cfg,
        protocol=proto,
        settings=settings,
        template=template,
        workers=args.workers,
        progress=not args.no_progress,
        command=command_line(),
    )
    ex = result["extraction"]
    print(
        f"features  {ex['cached']} cached, {ex['computed']} computed, {ex['scans_loaded']} scans loaded in "
        f"{ex['seconds']:.1f} s; regression {ex['regression_seconds']:.1f} s"
    )
    print()
    print(format_grid(result))
    for k, f in result["failures"].items():
        if f["count"]:
            print(f"k={k}: {f['count']} scans excluded by stage {f['by_stage']}")
    if args.json_out:
        write_json(args.json_out, result)
        print(f"wrote     {args.json_out}")
    if args.report:
        from cpd_viewer.evaluation.report import write_sweep_report

        print(f"wrote     {write_sweep_report(result, args.report)} (+ heat map)")
    cache.close()
    return 0
