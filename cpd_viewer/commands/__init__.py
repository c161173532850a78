"""CLI subcommands: one module each, with ``register(subparsers)`` and ``run(args) -> int``.

A command module imports only the standard library and the light config helpers at module
level; everything heavy (numpy, open3d, torch, viser) waits inside ``run`` so ``--help`` is fast.
``cpd_viewer.cli`` imports each one and lists it in ``SUBCOMMANDS``.
"""

from __future__ import annotations

from cpd_viewer.commands.options import add_pipeline_options as add_pipeline_options
from cpd_viewer.commands.options import (
    pipeline_config_from_args as pipeline_config_from_args,
)
