"""``cpd-viewer features WORKSPACE``: compute the missing features of a workspace's scans.

Both cached vectors of every scan (the CPD vector under the workspace config and the model's
feature set) through the feature cache: what is cached is skipped, so after a code or config
change only what changed is recomputed; failures are recorded with their stage (the app's "a
stage failed" filter) and never become zeros. ``--predict`` then stores the active model's
predictions for every scan (suggestions and the uncertainty queue without waiting).
"""

from __future__ import annotations

import argparse
import os
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "features",
        help="compute the missing features of a workspace's scans (both cores)",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
    )
    p.add_argument("workspace", metavar="WORKSPACE", help="workspace directory")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="processes (default 2)")
    p.add_argument("--predict", action="store_true", help="then store the active model's predictions for every scan")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cpd_viewer.workspace import Workspace

    ws = Workspace.open(args.workspace)
    try:
        tty = sys.stderr.isatty()

        def bar(done: int, total: int) -> None:
            if tty or done == total:
                print(f"\rfeatures {done}/{total}", end="\n" if done == total else "", file=sys.stderr, flush=True)

        rep = ws.compute_features(workers=args.workers, progress=bar)
        stages = ", ".join(f"{n} at {st}" for st, n in sorted(rep.failed_stages.items()))
        print(
            f"features ({ws.model_features}, config {ws.config_hash}): {rep.computed} computed, {rep.failed} failed"
            + (f" ({stages})" if stages else "")
            + f", {rep.cached} already cached"
        )
        if args.predict:
            rec = ws.active_model()
            if rec is None:
                print(f"no model for feature set {ws.model_features} under this config: retrain first", file=sys.stderr)
                return 1
            n = ws.predict_all(rec.version)
            print(f"model v{rec.version}: {n} predictions stored")
    finally:
        ws.close()
    return 0
