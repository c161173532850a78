"""CLI subcommands: one module each, with ``register(subparsers)`` and ``run(args) -> int``."""

from __future__ import annotations

import argparse


def add_pipeline_options(parser: argparse.ArgumentParser) -> None:
    """Options every pipeline-running command shares: a config file, --k, --p and --set."""
    parser.add_argument("--config", help="pipeline config JSON (as written beside outputs)")
    parser.add_argument("--k", type=int, help="kNN neighbours for normals (normals.k)")
    parser.add_argument("--p", type=int, help="feature vector length (features.p)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override any config field, e.g. --set plane.threshold_mm=0.2 (repeatable)",
    )


def pipeline_config_from_args(args: argparse.Namespace):
    """The effective ``PipelineConfig`` from --config, --set, --k and --p (in that order)."""
    from cpd_viewer.config import PipelineConfig, config_with, load_config_file

    cfg = load_config_file(args.config) if getattr(args, "config", None) else PipelineConfig()
    sets = list(getattr(args, "set", []) or [])
    if getattr(args, "k", None) is not None:
        sets.append(f"normals.k={args.k}")
    if getattr(args, "p", None) is not None:
        sets.append(f"features.p={args.p}")
    return config_with(cfg, sets)
