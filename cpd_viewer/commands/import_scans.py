"""``cpd-viewer import WORKSPACE PATHS... [--manifest CSV]``: add scan files, folders, a labelled manifest."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "import",
        help="import scan files or folders (and a manifest CSV with labels) into a workspace",
        description="Copy scans into WORKSPACE/scans and register them (a scan already there, by content, "
        "is skipped). --manifest reads the synth manifest format (scan, fastener_id, angle_deg, "
        "direction, ...) and records its labels as annotator 'synthetic-truth' unless --no-labels.",
    )
    p.add_argument("workspace", metavar="WORKSPACE")
    p.add_argument("paths", nargs="*", metavar="PATH", help="scan files or folders (searched recursively)")
    p.add_argument("--manifest", action="append", default=[], metavar="CSV", help="manifest CSV (repeatable)")
    p.add_argument("--no-labels", action="store_true", help="import the manifest's scans without its labels")
    p.add_argument("--annotator", default=None, help="annotator recorded on manifest labels (default synthetic-truth)")
    p.add_argument("--units", default="auto", help="units of the files: auto (from the extent), mm, m, ...")
    p.add_argument("--link", action="store_true", help="register the files where they are instead of copying them")
    p.add_argument("--features", action="store_true", help="also compute features of the imported scans (both cores)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys

    from cpd_viewer.workspace import SYNTHETIC_ANNOTATOR, Workspace

    if not args.paths and not args.manifest:
        print("error: give scan files/folders and/or --manifest CSV", file=sys.stderr)
        return 2
    ws = Workspace.open(args.workspace)
    added: list[int] = []
    errors: list[str] = []
    if args.paths:
        r = ws.import_paths(args.paths, copy=not args.link, units=args.units)
        print(f"files: {r.summary()}")
        added += r.added + r.existing
        errors += r.errors
    for m in args.manifest:
        r = ws.import_manifest(
            m, copy=not args.link, label=not args.no_labels, annotator=args.annotator or SYNTHETIC_ANNOTATOR
        )
        print(f"{m}: {r.summary()}")
        added += r.added + r.existing
        errors += r.errors
    for e in errors[:20]:
        print(f"  skipped: {e}", file=sys.stderr)
    if len(errors) > 20:
        print(f"  ... and {len(errors) - 20} more", file=sys.stderr)
    if args.features and added:

        def bar(done: int, total: int) -> None:
            print(f"\rfeatures {done}/{total}", end="", file=sys.stderr, flush=True)

        rep = ws.compute_features(added, progress=bar)
        print(f"\nfeatures: {rep.computed} computed, {rep.failed} failed, {rep.cached} cached", file=sys.stderr)
    c = ws.store.counts()
    print(f"workspace {ws.root}: {c.total} scans, {c.labelled} labelled")
    ws.close()
    return 1 if errors and not added else 0
