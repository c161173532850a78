"""``cpd-viewer``: a thin command line over the same configs the library and the app use.

Each subcommand is a module of ``cpd_viewer.commands``, imported below and listed in
``SUBCOMMANDS``, with ``register(subparsers)`` and a ``run(args) -> int`` it sets as the parser
default. Command modules import only the standard library and the config helpers at module
level (heavy imports wait inside ``run``), so ``cpd-viewer --help`` imports no numpy, open3d,
torch or viser. A ``CpdError`` (or a config/argument ``ValueError``) becomes one line on stderr
and exit status 1, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from types import ModuleType

from cpd_viewer import __version__
from cpd_viewer.commands import (
    backup,
    batch,
    demo,
    evaluate,
    extract,
    features,
    import_scans,
    info,
    init,
    report,
    serve,
    sweep,
    synth,
    template,
)
from cpd_viewer.errors import CpdError, one_line

SUBCOMMANDS: tuple[ModuleType, ...] = (
    info,
    synth,
    template,
    extract,
    init,
    import_scans,
    features,
    batch,
    report,
    serve,
    demo,
    evaluate,
    sweep,
    backup,
)
"""The subcommand modules, in the order ``--help`` lists them (a new one: import it above, add it here)."""

COMMANDS: tuple[str, ...] = tuple(m.__name__.rpartition(".")[2] for m in SUBCOMMANDS)
"""Their module names under ``cpd_viewer.commands`` (``import_scans`` registers ``import``)."""


def build_parser() -> argparse.ArgumentParser:
    """The ``cpd-viewer`` parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="cpd-viewer",
        description="Rail fastener tightness from 3D scans (CPD method): inspect, extract, label, train.",
    )
    parser.add_argument("--version", action="version", version=f"cpd-viewer {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``cpd-viewer`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CpdError as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, IsADirectoryError, PermissionError) as err:
        # Config and argument errors raised by override/__post_init__ or the OS: one line, no traceback.
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
