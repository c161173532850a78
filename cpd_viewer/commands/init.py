"""``cpd-viewer init WORKSPACE``: create a workspace (database, folders, template and pipeline config)."""

from __future__ import annotations

import argparse

from cpd_viewer.commands import add_pipeline_options, pipeline_config_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "init",
        help="create a workspace directory (labels database, scans/, models/, features/)",
        description="Create WORKSPACE with workspace.json (template path, pipeline config, the model's feature set), the labels "
        "database cpd_viewer.sqlite, and scans/, models/, features/. An existing workspace is left as it is.",
    )
    p.add_argument("workspace", metavar="WORKSPACE", help="directory to create")
    p.add_argument("--template", help="fastener template directory (default: the shipped WJ-8)")
    p.add_argument("--features", default="gap-plus", metavar="NAME",
                   help="the model's feature set: gap-plus (default; the middle arch's gap to the insulation block, "
                   "bar radius measured from the scan), cpd (the paper's sorted distances, the reference) or "
                   "cpd-plus; changeable later in the app's Model tab")
    add_pipeline_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cpd_viewer.config import config_hash
    from cpd_viewer.workspace import Workspace

    existed = Workspace.exists(args.workspace)
    ws = Workspace.init(args.workspace, template=args.template, cfg=pipeline_config_from_args(args),
                        features=args.features)
    ws.template  # noqa: B018 - fail now on a bad template
    c = ws.store.counts()
    if existed:
        print(f"workspace {ws.root} already exists: {c.total} scans, {c.labelled} labelled, feature set "
              f"{ws.model_features} (unchanged)")
    else:
        print(f"created workspace {ws.root} (template {ws.template.name}, config {config_hash(ws.cfg)}, "
              f"feature set {ws.model_features})")
        print(f"next: cpd-viewer import {args.workspace} SCANS... ; cpd-viewer serve {args.workspace}")
    ws.close()
    return 0
