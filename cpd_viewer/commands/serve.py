"""``cpd-viewer serve WORKSPACE``: the web app on a workspace (labelling, stage layers, retraining)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="open the web viewer on a workspace (label scans, inspect stages, retrain)",
        description="Serve the browser app on WORKSPACE. Loopback only unless --host says otherwise; any other "
        "host needs an access token (one is generated and printed in the URL unless --token gives them). Each "
        "browser tab gets its own scan, camera and controls, the labels database is shared.",
    )
    p.add_argument("workspace", metavar="WORKSPACE", help="workspace directory (create one with `cpd-viewer init`)")
    add_server_options(p)
    p.set_defaults(func=run)


def add_server_options(p: argparse.ArgumentParser) -> None:
    """The options ``serve`` and ``demo`` share."""
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; another address, e.g. 0.0.0.0, needs an access token)",
    )
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if busy)")
    p.add_argument(
        "--shared",
        action="store_true",
        help="one view shared by every browser (a demo screen) instead of one per tab; loopback only",
    )
    p.add_argument("--annotator", help="the annotator name of every browser (default: each browser is asked for one)")
    p.add_argument(
        "--token",
        action="append",
        default=[],
        metavar="[NAME=]TOKEN",
        help="an access token browsers must give (repeat for several; NAME= binds it to an annotator). "
        "Default for a non-loopback --host: one random token, printed in the URL",
    )
    p.add_argument(
        "--max-upload-mb", type=float, default=512.0, help="largest scan a browser may upload (MB, default 512)"
    )
    p.add_argument(
        "--max-scans",
        type=int,
        default=20_000,
        help="uploads are refused once the workspace holds this many scans (default 20000)",
    )


def serve_from_args(workspace: str, args: argparse.Namespace) -> None:
    """Run ``cpd_viewer.gui.app.serve`` with the server options of ``args``."""
    from cpd_viewer.errors import CpdError
    from cpd_viewer.gui.app import serve
    from cpd_viewer.gui.uploads import MiB, UploadLimits

    try:
        limits = UploadLimits(max_bytes=max(1, int(args.max_upload_mb * MiB)), max_scans=args.max_scans)
    except ValueError as err:
        raise CpdError(f"serve: {err}") from err
    serve(
        workspace,
        host=args.host,
        port=args.port,
        shared=args.shared,
        annotator=args.annotator,
        tokens=args.token,
        limits=limits,
    )


def run(args: argparse.Namespace) -> int:
    serve_from_args(args.workspace, args)
    return 0
