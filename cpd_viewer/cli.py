"""``cpd-viewer``: a thin command line over the same configs the library and the app use.

Each subcommand lives in ``cpd_viewer/commands/<name>.py`` with ``register(subparsers)`` (cheap:
no heavy imports at module level) and a ``run(args) -> int`` it sets as the parser default.
A ``CpdError`` becomes one line on stderr and exit status 1, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from cpd_viewer import __version__
from cpd_viewer.errors import CpdError

COMMANDS: tuple[str, ...] = (
    "info",
    "synth",
    "template",
    "extract",
    "init",
    "import_scans",
    "features",
    "serve",
    "demo",
    "evaluate",
    "sweep",
    "backup",
)
"""Subcommand modules under ``cpd_viewer.commands``, in the order ``--help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cpd-viewer",
        description="Rail fastener tightness from 3D scans (CPD method): inspect, extract, label, train.",
    )
    parser.add_argument("--version", action="version", version=f"cpd-viewer {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"cpd_viewer.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CpdError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, IsADirectoryError, PermissionError) as err:
        # Config and argument errors raised by __post_init__ or the OS: one line, no traceback.
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
