"""``cpd-viewer evaluate DATASET|--synth NxR``: the paper's methods and baselines on the same
fastener-grouped splits, RMSE in states / degrees / mm.

DATASET is a directory written by ``cpd-viewer synth`` (manifest.csv + scans) or a manifest CSV
of real scans (columns scan|path, fastener_id|fastener, angle_deg, optional direction, repeat,
units). ``--synth 50x5`` evaluates a *virtual* synthetic dataset instead: each scan is generated
in the extraction worker and only its features are cached.

Features are cached (``--cache``, default DATASET/.cache, or ~/.cache/cpd_viewer/eval for
``--synth``) by scan content hash + pipeline config + method, so a second run computes nothing.
Scans whose pipeline fails are excluded and reported (count, stage, first messages).

Prints per method: RMSE states / deg / mm (mean +- std over repetitions, best and worst
repetition), per-state RMSE and tightening vs loosening. ``--json OUT`` writes every figure
(schema: ``cpd_viewer/evaluation/evaluate.py``); ``--report DIR`` writes report.md + PNGs.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

from cpd_viewer.commands.options import (
    add_pipeline_options,
    add_set_option,
    field_values,
    pipeline_config_from_args,
    synth_section,
)

DEFAULT_METHODS = "cpd,icp,gap,centerline-icp,gap-plus,cpd-plus"
SYNTH_SET = synth_section("--synth-set")
"""``--synth-set``: the synthetic scanner's and fastener's fields (``--synth`` datasets)."""


def add_dataset_options(p: argparse.ArgumentParser) -> None:
    """DATASET | --synth, the synthetic generator's options, the cache and workers."""
    p.add_argument("dataset", nargs="?", help="a `cpd-viewer synth` directory or a manifest CSV of labelled scans")
    p.add_argument(
        "--synth",
        metavar="N[xR]",
        help="virtual synthetic dataset: N fasteners x R repeats (default R=5), "
        "generated on the fly (e.g. 50x5 = the paper's 3,500 scans)",
    )
    p.add_argument("--seed", type=int, default=0, help="synthetic dataset seed (default 0)")
    p.add_argument(
        "--world",
        default="default",
        help="synthetic world of --synth (cpd_viewer.synth.worlds: "
        "family[/tolerances[/camera]], e.g. wide, hex-flange/wide; default: default)",
    )
    p.add_argument(
        "--scale", type=float, default=1.0, help="synthetic camera resolution factor (1 = 1280x1024; default 1)"
    )
    add_set_option(p, SYNTH_SET, "scanner.projector_baseline_mm=0")
    p.add_argument("--template", help="template directory (default: the shipped WJ-8)")
    p.add_argument(
        "--cache",
        metavar="DIR",
        help="feature cache directory (default DATASET/.cache; ~/.cache/cpd_viewer/eval for --synth)",
    )
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="extraction processes (default 2)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--plugin",
        action="append",
        default=[],
        metavar="MODULE",
        help="import a module that registers extra methods (repeatable)",
    )


def add_protocol_options(p: argparse.ArgumentParser, *, split: bool = True) -> None:
    """The split protocol and the regression settings."""
    if split:
        p.add_argument(
            "--split",
            default="holdout",
            choices=("holdout", "lofo", "kfold"),
            help="holdout: the paper's random 45/5 fasteners x repetitions; lofo: leave one fastener out; "
            "kfold: grouped k-fold (default holdout)",
        )
        p.add_argument("--folds", type=int, default=5, help="kfold: number of folds (default 5)")
    p.add_argument("--test-fasteners", type=int, default=5, help="holdout: test fasteners per repetition (default 5)")
    p.add_argument("--repetitions", type=int, default=10, help="holdout: repetitions (default 10)")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the splits and the nets (default 0)")
    p.add_argument("--trainer", default="lm", choices=("lm", "lbfgs", "adam"), help="net trainer (default lm)")
    p.add_argument("--hidden", type=int, default=10, help="hidden sigmoid units (default 10)")
    p.add_argument("--members", type=int, default=1, help="nets per fit (>1: an ensemble; default 1, the paper)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="compare CPD with the paper's baselines on fastener-grouped splits",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataset_options(p)
    p.add_argument("--methods", default=DEFAULT_METHODS, help=f"comma-separated methods (default {DEFAULT_METHODS})")
    add_protocol_options(p)
    p.add_argument("--json", dest="json_out", metavar="OUT", help="write every figure and prediction as JSON")
    p.add_argument("--report", metavar="DIR", help="write report.md and PNG figures to DIR")
    p.add_argument(
        "--from-json",
        metavar="JSON",
        help="no computation: print the table and (with --report) redraw the report from a saved --json",
    )
    p.add_argument(
        "--prefetch-k",
        default="",
        metavar="K,K",
        help="also cache CPD profiles for these k in the same pass (for a later `sweep`)",
    )
    g = p.add_argument_group("robustness across synthetic worlds (with --synth NxR)")
    g.add_argument(
        "--worlds",
        metavar="W,W",
        help="evaluate on each of these worlds (with their templates) and print "
        "method x world next to each method's floor, e.g. default,wide,hex-flange/wide",
    )
    g.add_argument(
        "--cross", default="", metavar="A:B,C:D", help="also fit on all fasteners of world A and test on all of world B"
    )
    g.add_argument(
        "--learning-curve",
        default="",
        metavar="M,M",
        help="learning curves (held-out RMSE vs labelled fasteners, 2-sigma coverage) of these methods",
    )
    g.add_argument(
        "--learning-sizes",
        default="1,2,3,5,10,20,45",
        metavar="N,N",
        help="labelled fasteners of the learning curves (default 1,2,3,5,10,20,45)",
    )
    g.add_argument("--learning-repetitions", type=int, default=5, help="learning-curve repetitions (default 5)")
    add_pipeline_options(p, extra_sections=(SYNTH_SET,))
    p.set_defaults(func=run)


def open_from_args(args: argparse.Namespace):
    """(dataset, cache, template) from the shared options."""
    from cpd_viewer.evaluation.datasets import open_dataset
    from cpd_viewer.evaluation.methods import load_plugins
    from cpd_viewer.store.features import FeatureCache
    from cpd_viewer.template import load_template

    load_plugins(args.plugin)
    ds = open_dataset(
        args.dataset,
        synth=args.synth,
        seed=args.seed,
        scale=args.scale,
        sets=args.synth_set,
        world=getattr(args, "world", "default"),
    )
    if args.cache:
        root = Path(args.cache)
    elif args.synth:
        root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cpd_viewer" / "eval"
    else:
        d = Path(args.dataset)
        root = (d if d.is_dir() else d.parent) / ".cache"
    cache = FeatureCache(root)
    if args.template or not args.synth:
        return ds, cache, load_template(args.template)
    from cpd_viewer.evaluation.worlds import world_template
    from cpd_viewer.synth.worlds import world

    return ds, cache, world_template(world(args.world, scale=args.scale), cache.root)


def settings_from_args(args: argparse.Namespace):
    """(Protocol, RegressionSettings)."""
    from cpd_viewer.evaluation.evaluate import Protocol
    from cpd_viewer.evaluation.methods import RegressionSettings

    proto = Protocol(
        split=getattr(args, "split", "holdout"),
        n_test_fasteners=args.test_fasteners,
        repetitions=args.repetitions,
        k_folds=getattr(args, "folds", 5),
        seed=args.split_seed,
    )
    return proto, RegressionSettings(trainer=args.trainer, hidden=args.hidden, members=args.members)


def command_line() -> str:
    """The command as typed (for reports)."""
    return "cpd-viewer " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def format_table(result: dict) -> str:
    """The printed summary: per method, per state, per direction."""
    ms = result["methods"]
    reps = result["protocol"]["repetitions"]

    def f(x, nd=4):
        return "   n/a" if x is None else f"{x:.{nd}f}"

    L = [
        f"{'method':<15} {'RMSE states':>17} {'best':>7} {'worst':>7} {'RMSE deg':>15} {'RMSE mm':>17} "
        f"{'paper':>7} {'used/failed':>12}"
    ]
    for name, m in ms.items():
        s = m["summary"]
        rr = {r["rep"]: r["metrics"]["rmse_states"] for r in m["repetitions"]}
        L.append(
            f"{name:<15} {f(s['rmse_states']['mean'])} +- {f(s['rmse_states']['std'])} "
            f"{f(rr.get(s['best_repetition'])):>7} {f(rr.get(s['worst_repetition'])):>7} "
            f"{f(s['rmse_deg']['mean'], 2):>6} +- {f(s['rmse_deg']['std'], 2):>5} "
            f"{f(s['rmse_mm']['mean'])} +- {f(s['rmse_mm']['std'])} "
            f"{f(m.get('paper_rmse_states')):>7} {m['n_scans_valid']:>6}/{m['n_scans_failed']:<5}"
        )
    L.append(f"(mean +- std over {reps} repetitions; best/worst repetition RMSE in states; paper = Table 4)")
    L.append("")
    L.append("per-state RMSE (states, pooled over repetitions):")
    L.append(f"{'state':<12}" + "".join(f"{n:>16}" for n in ms))
    for j in range(7):
        L.append(
            f"{j + 1} ({45 * j:>3} deg)"
            + "".join(f"{f(m['per_state'][j]['rmse_states_pooled']):>16}" for m in ms.values())
        )
    L.append("")
    L.append("tightening vs loosening (states, pooled):")
    for d in ("tighten", "loosen"):
        L.append(
            f"{d:<12}"
            + "".join(f"{f(m['per_direction'].get(d, {}).get('rmse_states_pooled')):>16}" for m in ms.values())
        )
    fails = [(n, m["failures"]) for n, m in ms.items() if m["failures"]["count"]]
    if fails:
        L.append("")
        L.append("excluded scans (pipeline or feature failures):")
        for n, fl in fails:
            L.append(f"  {n}: {fl['count']} by stage {fl['by_stage']}")
            for e in fl["examples"][:3]:
                L.append(f"    {e}")
    return "\n".join(L)


def _from_json(args: argparse.Namespace) -> int:
    import json

    from cpd_viewer.evaluation.datasets import DatasetError

    try:
        result = json.loads(Path(args.from_json).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{args.from_json}: cannot read ({err})") from err
    if result.get("format") != "cpd_viewer.evaluation/1":
        raise DatasetError(f"{args.from_json}: not an evaluation result (format {result.get('format')!r})")
    print(f"from      {args.from_json}: {result.get('command', '')}")
    print(format_table(result))
    if args.report:
        from cpd_viewer.evaluation.report import write_evaluation_report

        print(f"wrote     {write_evaluation_report(result, args.report)} (+ PNG figures)")
    return 0


def _run_worlds(args: argparse.Namespace) -> int:
    from cpd_viewer.evaluation.datasets import DatasetError, parse_synth_spec
    from cpd_viewer.evaluation.methods import load_plugins
    from cpd_viewer.evaluation.robustness_report import format_robustness, write_robustness_report
    from cpd_viewer.evaluation.run import write_json
    from cpd_viewer.evaluation.worlds import evaluate_worlds
    from cpd_viewer.store.features import FeatureCache
    from cpd_viewer.synth.worlds import world

    if not args.synth or args.dataset:
        raise DatasetError("--worlds needs --synth N[xR] (virtual synthetic datasets of each world), not a DATASET")
    n, r = parse_synth_spec(args.synth)
    worlds = [w.strip() for w in args.worlds.split(",") if w.strip()]
    cross = []
    for item in (c.strip() for c in args.cross.split(",") if c.strip()):
        a, sep, b = item.partition(":")
        if not sep or not a or not b:
            raise ValueError(f"--cross {item!r}: expected TRAIN_WORLD:TEST_WORLD")
        cross.append((a, b))
    for w in {*worlds, *(x for c in cross for x in c)}:
        world(w)  # unknown names: one line, before any work
    load_plugins(args.plugin)
    cfg = pipeline_config_from_args(args)
    proto, settings = settings_from_args(args)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    learning = [m.strip() for m in args.learning_curve.split(",") if m.strip()]
    sizes = [int(v) for v in args.learning_sizes.split(",") if v.strip()]
    root = (
        Path(args.cache)
        if args.cache
        else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cpd_viewer" / "eval"
    )
    cache = FeatureCache(root)
    print(f"worlds    {', '.join(worlds)}: {n} fasteners x {r} repeats each, scale {args.scale}, seed {args.seed}")
    print(f"cache     {cache.root}")
    sys.stdout.flush()
    result = evaluate_worlds(
        worlds,
        methods,
        n_fasteners=n,
        repeats=r,
        cache=cache,
        seed=args.seed,
        scale=args.scale,
        cfg=cfg,
        protocol=proto,
        settings=settings,
        cross=cross,
        learning=learning,
        learning_sizes=sizes,
        learning_repetitions=args.learning_repetitions,
        workers=args.workers,
        progress=not args.no_progress,
        command=command_line(),
        log=lambda m: print(f"          {m}", flush=True),
    )
    print()
    print(format_robustness(result))
    if args.json_out:
        write_json(args.json_out, result)
        print(f"\nwrote     {args.json_out}")
    if args.report:
        print(f"wrote     {write_robustness_report(result, args.report)}")
    cache.close()
    return 0


def run(args: argparse.Namespace) -> int:
    from cpd_viewer.evaluation.run import evaluate_dataset, write_json

    if args.from_json:
        return _from_json(args)
    if getattr(args, "worlds", None):
        return _run_worlds(args)
    cfg = pipeline_config_from_args(args)
    prefetch_k = field_values(args.prefetch_k, "--prefetch-k", "normals.k", allow_empty=True)
    ds, cache, template = open_from_args(args)
    proto, settings = settings_from_args(args)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods:
        raise ValueError("--methods is empty")
    desc = ds.describe()
    print(
        f"dataset   {desc['kind']}: {desc['n_scans']} scans of {desc['n_fasteners']} fasteners"
        + (f" ({desc['synth']}, seed {desc['seed']}, scale {desc['scale']})" if desc["kind"] == "synth-virtual" else "")
    )
    print(f"cache     {cache.root}")
    print(f"config    k={cfg.normals.k} p={cfg.features.p}; methods {', '.join(methods)}; split {proto.split}")
    sys.stdout.flush()
    result = evaluate_dataset(
        ds,
        methods,
        cache=cache,
        cfg=cfg,
        protocol=proto,
        settings=settings,
        template=template,
        workers=args.workers,
        progress=not args.no_progress,
        command=command_line(),
        prefetch_k=prefetch_k,
    )
    ex = result["extraction"]
    print(
        f"features  {ex['cached']} cached, {ex['computed']} computed, {ex['failed_now']} failures recorded, "
        f"{ex['scans_loaded']} scans loaded in {ex['seconds']:.1f} s; regression {ex['regression_seconds']:.1f} s"
    )
    for e in ex["errors"][:5]:
        print(f"error     {e}", file=sys.stderr)
    print()
    print(format_table(result))
    if args.json_out:
        write_json(args.json_out, result)
        print(f"\nwrote     {args.json_out}")
    if args.report:
        from cpd_viewer.evaluation.report import write_evaluation_report

        path = write_evaluation_report(result, args.report)
        print(f"wrote     {path} (+ PNG figures)")
    cache.close()
    return 0
