"""``cpd-viewer synth``: a synthetic WJ-8 data set in the paper's protocol (scans + manifest)."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "synth",
        help="generate synthetic WJ-8 fastener scans (paper protocol) with a manifest of the truth",
        description=(
            "Scan N synthetic WJ-8 fasteners with a simulated structured-light camera: per fastener "
            "tightening 0, 45, ..., 270 degrees then loosening 270 ... 0, each state R times. Writes "
            "one scan per step (mm, camera frame), manifest.csv (labels and truth) and "
            "synth_config.json. Deterministic from --seed whatever --workers is."
        ),
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (must be empty unless --force)")
    p.add_argument("--fasteners", type=int, default=2, metavar="N", help="number of fasteners (default 2)")
    p.add_argument("--repeats", type=int, default=5, metavar="R", help="scans per state and direction (default 5)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument(
        "--scale",
        type=float,
        default=1.0,
        metavar="F",
        help="resolution factor: 1 = 1280 x 1024 px, 0.25 = 320 x 256 (default 1)",
    )
    p.add_argument(
        "--format",
        dest="fmt",
        default="ply",
        choices=("ply", "pcd", "npy"),
        help="ply: binary float32 points (default); pcd/npy: organized H x W x 3 grid with NaN holes",
    )
    p.add_argument("--workers", type=int, default=2, metavar="W", help="processes (default 2)")
    p.add_argument(
        "--truth",
        action="store_true",
        help="also write <scan>_truth.npz (per-pixel part labels, outlier mask, normals, centerline)",
    )
    p.add_argument("--force", action="store_true", help="replace the synthetic files of a previous run in DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--line",
        type=int,
        default=None,
        metavar="SLEEPERS",
        help="write a line instead: SLEEPERS x 4 fasteners with positions, mostly tight, some loose, a few "
        "failures, in two inspections (a few loosen in the second); for cpd-viewer batch",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a config field, e.g. --set scanner.projector_baseline_mm=0 or "
        "--set fastener.rod_radius_mm=7 (JSON values; repeatable)",
    )
    p.set_defaults(func=run)
    return p


def configs_from_sets(sets: list[str], scale: float):
    """(ScannerConfig, FastenerConfig) with ``scanner.x=v`` / ``fastener.x=v`` overrides applied."""
    from cpd_viewer.config import override
    from cpd_viewer.synth import FastenerConfig, ScannerConfig

    cfgs = override({"scanner": ScannerConfig(scale=scale), "fastener": FastenerConfig()}, sets, option="--set")
    return cfgs["scanner"], cfgs["fastener"]


def run(args: argparse.Namespace) -> int:
    from cpd_viewer.synth.dataset import generate

    scfg, fcfg = configs_from_sets(args.set, args.scale)
    if args.line is not None:
        from cpd_viewer.synth.line import LineSpec, generate_line

        manifests = generate_line(
            args.out,
            LineSpec(sleepers=args.line),
            seed=args.seed,
            scanner_cfg=scfg,
            fastener_cfg=fcfg,
            fmt=args.fmt,
            workers=args.workers,
            force=args.force,
            progress=not args.no_progress,
        )
        print(
            f"wrote a line of {args.line} sleepers x 4 fasteners in {len(manifests)} inspections: "
            + ", ".join(str(m) for m in manifests),
            file=sys.stdout,
        )
        return 0
    manifest = generate(
        args.out,
        n_fasteners=args.fasteners,
        repeats=args.repeats,
        seed=args.seed,
        scanner_cfg=scfg,
        fastener_cfg=fcfg,
        fmt=args.fmt,
        workers=args.workers,
        force=args.force,
        truth=args.truth,
        progress=not args.no_progress,
    )
    n = args.fasteners * 14 * args.repeats
    print(f"wrote {n} scans ({args.fmt}) and {manifest}", file=sys.stdout)
    return 0
