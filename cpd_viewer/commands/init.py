"""``cpd-viewer init WORKSPACE``: create a workspace (database, folders, template and pipeline config)."""

from __future__ import annotations

import argparse

from cpd_viewer.commands import add_pipeline_options, pipeline_config_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "init",
        help="create a workspace directory (labels database, scans/, models/, features/)",
        description="Create WORKSPACE with workspace.json (template path, pipeline config, the model's feature set), "
        "the labels database cpd_viewer.sqlite, and scans/, models/, features/. "
        "An existing workspace is left as it is.",
    )
    p.add_argument("workspace", metavar="WORKSPACE", help="directory to create")
    p.add_argument(
        "--template",
        action="append",
        default=[],
        metavar="[TYPE=]DIR",
        help="fastener template directory (default: the shipped WJ-8; its name is the default fastener "
        "type); TYPE=DIR maps another fastener type to its template (repeatable: a manifest's "
        "fastener_type column picks each scan's)",
    )
    p.add_argument(
        "--features",
        default="gap-plus",
        metavar="NAME",
        help="the model's feature set: gap-plus (default; the middle arch's gap to the insulation block, "
        "bar radius measured from the scan), cpd (the paper's sorted distances, the reference) or "
        "cpd-plus; changeable later in the app's Model tab",
    )
    add_pipeline_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cpd_viewer.config import config_hash
    from cpd_viewer.workspace import Workspace
    from cpd_viewer.workspace.types import parse_template_pairs

    existed = Workspace.exists(args.workspace)
    default, pairs = parse_template_pairs(args.template)
    ws = Workspace.init(
        args.workspace, template=default, cfg=pipeline_config_from_args(args), features=args.features, templates=pairs
    )
    for t, d in pairs.items() if existed else ():
        ws.add_template(t, d)
    ws.template  # noqa: B018 - fail now on a bad template
    c = ws.store.counts()
    if existed:
        print(
            f"workspace {ws.root} already exists: {c.total} scans, {c.labelled} labelled, feature set "
            f"{ws.model_features} (unchanged)"
        )
    else:
        types = ", ".join(ws.fastener_types)
        print(
            f"created workspace {ws.root} (fastener types {types}, config {config_hash(ws.cfg)}, "
            f"feature set {ws.model_features})"
        )
        print(f"next: cpd-viewer import {args.workspace} SCANS... ; cpd-viewer serve {args.workspace}")
    ws.close()
    return 0
