"""``cpd-viewer backup WORKSPACE OUT`` and ``cpd-viewer restore ARCHIVE DEST``."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "backup",
        help="write a workspace backup archive (labels database, models, workspace.json), safe while the app runs",
        description="Write OUT, one tar archive (.tar, or gzip-compressed .tar.gz / .tgz) of WORKSPACE: the labels "
        "database copied with SQLite's online backup (a consistent snapshot while the app or another process "
        "writes), the model files it registers, workspace.json, and with --features / --scans the feature cache "
        "and the scan files. Restore it with `cpd-viewer restore`.",
    )
    p.add_argument("workspace", metavar="WORKSPACE", help="the workspace directory")
    p.add_argument("out", metavar="OUT", help="the archive to write (an existing directory: a timestamped name in it)")
    p.add_argument("--features", action="store_true", help="include the feature cache (recomputable)")
    p.add_argument("--scans", action="store_true", help="include the scan files under the workspace")
    p.set_defaults(func=run_backup)

    r = subparsers.add_parser(
        "restore",
        help="restore a backup archive into a new workspace directory",
        description="Restore ARCHIVE (written by `cpd-viewer backup`) into DEST, which must not exist or be an empty "
        "directory. Every file is checked against the archive's manifest (sha256, size), the databases with "
        "SQLite's integrity check and each model against its sidecar; DEST appears only when all of it is sound.",
    )
    r.add_argument("archive", metavar="ARCHIVE", help="the backup archive")
    r.add_argument("dest", metavar="DEST", help="the directory to create")
    r.set_defaults(func=run_restore)


def run_backup(args: argparse.Namespace) -> int:
    from cpd_viewer.workspace import backup_workspace

    rep = backup_workspace(args.workspace, args.out, include_features=args.features, include_scans=args.scans)
    print(f"backup {rep.summary()}")
    for line in rep.skipped:
        print(f"  skipped: {line}")
    return 0


def run_restore(args: argparse.Namespace) -> int:
    from cpd_viewer.workspace import Workspace, restore_workspace

    dest = restore_workspace(args.archive, args.dest)
    ws = Workspace.open(dest)
    c = ws.store.counts()
    print(f"restored workspace {ws.root}: {c.total} scans, {c.labelled} labelled, {len(ws.store.list_models())} models")
    ws.close()
    return 0
