"""``cpd-viewer report WORKSPACE --inspection ID``: the maintenance list of an inspection.

Writes, to ``--out`` (default WORKSPACE/reports/ID): ``maintenance.csv`` (the fasteners to
re-tighten, to inspect by hand because their scan failed, or to re-scan because the estimate is
uncertain, by position, with their scans), ``fasteners.csv`` / ``.parquet`` (every fastener:
estimate, change since the previous inspection, alerts) and ``index.html``, a readable static
page with the line as a strip (filters, zoom along the kilometres), the state per km and the
change between inspections. Needs a batch of the inspection first (``cpd-viewer batch``).
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report",
        help="write an inspection's maintenance list (CSV) and its line strip (static HTML)",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
    )
    p.add_argument("workspace", metavar="WORKSPACE", help="workspace directory")
    p.add_argument("--inspection", metavar="ID", help="the inspection (default: the latest)")
    p.add_argument("--out", metavar="DIR", help="output directory (default WORKSPACE/reports/ID)")
    p.add_argument(
        "--tight-state",
        type=int,
        default=7,
        metavar="Q",
        help="states below Q are loose and listed for re-tightening (default 7: fully tight)",
    )
    p.add_argument(
        "--uncertain-deg",
        type=float,
        default=22.5,
        metavar="DEG",
        help="an ensemble spread above DEG degrees is uncertain (default 22.5: half a state)",
    )
    p.add_argument(
        "--loosened-states",
        type=int,
        default=1,
        metavar="N",
        help="a drop of more than N states since the last inspection is the 'loosened' alert (default 1)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cpd_viewer.errors import CpdError
    from cpd_viewer.line.report import write_report
    from cpd_viewer.line.status import Thresholds
    from cpd_viewer.workspace import Workspace

    th = Thresholds(
        tight_state=args.tight_state, uncertain_std_deg=args.uncertain_deg, loosened_states=args.loosened_states
    )
    ws = Workspace.open(args.workspace)
    try:
        ins = ws.store.list_inspections()
        if not ins:
            raise CpdError(f"{ws.root}: no inspection recorded yet: run cpd-viewer batch first")
        iid = args.inspection or ins[-1].id
        if iid not in {i.id for i in ins}:
            raise CpdError(f"{ws.root}: no inspection {iid!r} (recorded: {', '.join(i.id for i in ins)})")
        safe = "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in iid)
        out = Path(args.out) if args.out else ws.root / "reports" / safe
        rep = write_report(ws.store, iid, out, thresholds=th, title=f"{ws.settings.name}: inspection {iid}")
        c = rep.counts
        print(
            f"report {iid}: {c['fasteners']} fasteners: {c['tight']} tight, {c['loose']} loose, {c['failed']} failed, "
            f"{c['uncertain']} uncertain, {c['changed']} changed ({c['loosened']} loosened, "
            f"{c['turned-back']} turned back); {rep.maintenance} to act on"
        )
        for f in rep.files:
            print(f"  {f}")
    finally:
        ws.close()
    return 0
