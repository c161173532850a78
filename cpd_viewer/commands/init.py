"""``cpd-viewer init WORKSPACE``: create a workspace (database, folders, template and pipeline config)."""

from __future__ import annotations

import argparse

from cpd_viewer.commands import add_pipeline_options, pipeline_config_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "init",
        help="create a workspace directory (labels database, scans/, models/, features/)",
        description="Create WORKSPACE with workspace.json (template path, pipeline config), the labels "
        "database cpd_viewer.sqlite, and scans/, models/, features/. An existing workspace is left as it is.",
    )
    p.add_argument("workspace", metavar="WORKSPACE", help="directory to create")
    p.add_argument("--template", help="fastener template directory (default: the shipped WJ-8)")
    add_pipeline_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cpd_viewer.config import config_hash
    from cpd_viewer.workspace import Workspace

    existed = Workspace.exists(args.workspace)
    ws = Workspace.init(args.workspace, template=args.template, cfg=pipeline_config_from_args(args))
    ws.template  # noqa: B018 - fail now on a bad template
    c = ws.store.counts()
    if existed:
        print(f"workspace {ws.root} already exists: {c.total} scans, {c.labelled} labelled (unchanged)")
    else:
        print(f"created workspace {ws.root} (template {ws.template.name}, config {config_hash(ws.cfg)})")
        print(f"next: cpd-viewer import {args.workspace} SCANS... ; cpd-viewer serve {args.workspace}")
    ws.close()
    return 0
