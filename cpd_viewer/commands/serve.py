"""``cpd-viewer serve WORKSPACE``: the web app on a workspace (labelling, stage layers, retraining)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="open the web viewer on a workspace (label scans, inspect stages, retrain)",
        description="Serve the browser app on WORKSPACE. Loopback only unless --host says otherwise; "
        "each browser tab gets its own scan, camera and controls, the labels database is shared.",
    )
    p.add_argument("workspace", metavar="WORKSPACE", help="workspace directory (create one with `cpd-viewer init`)")
    add_server_options(p)
    p.set_defaults(func=run)


def add_server_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for the network)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if busy)")
    p.add_argument("--shared", action="store_true", help="one view shared by every browser (a demo screen) instead of one per tab")
    p.add_argument("--annotator", help="default annotator name shown in new tabs (default: your login name)")


def run(args: argparse.Namespace) -> int:
    from cpd_viewer.gui.app import serve

    serve(args.workspace, host=args.host, port=args.port, shared=args.shared, annotator=args.annotator)
    return 0
