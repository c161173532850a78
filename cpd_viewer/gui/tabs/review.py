"""The Review tab: several annotators at a glance: agreement between annotators (quadratic-
weighted kappa on the states) and with golden scans, per-annotator statistics, disagreements to
review, and the consistency check along each fastener's sequence."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import viser

from cpd_viewer.store import agreement as ag

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session

MAX_ROWS = 25


def _f(v: float, fmt: str = "{:.2f}") -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)


def review_markdown(
    report: ag.AgreementReport,
    stats: list[ag.AnnotatorStats],
    conflicts: list[ag.Conflict],
    issues: list[ag.SequenceIssue],
    n_golden: int,
) -> str:
    """The tab's text (plain Markdown; tested as a string)."""
    lines = [
        f"**Agreement** on {report.n_scans} doubly-labelled scans ({report.n_pairs} pairs): "
        f"quadratic-weighted κ **{_f(report.kappa)}**, same state {_f(report.exact, '{:.0%}')}"
        + (f" · {n_golden} golden scans" if n_golden else ""),
        "",
    ]
    if stats:
        lines += [
            "| annotator | labels | scans | shared | κ vs others "
            "| golden | golden exact | κ vs golden | undone | unsure |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for a in stats:
            lines.append(
                f"| {a.annotator} | {a.labels} | {a.scans} | {a.shared_scans} | {_f(a.kappa_others)} | "
                f"{a.golden_scans} | {_f(a.golden_exact, '{:.0%}')} | {_f(a.kappa_golden)} | "
                f"{a.retracts} | {a.unsure} |"
            )
        lines.append("")
    lines.append(f"**Disagreements to review: {len(conflicts)}** (filter *Disagreements (review)*)")
    for c in conflicts[:MAX_ROWS]:
        lines.append(f"- #{c.scan_id}: {c.describe()}")
    lines += [
        "",
        f"**Sequence check: {len(issues)} issue(s)** (tightening never goes down, loosening never up, "
        "no jumps of 2+ states between consecutive scans)",
    ]
    for i in issues[:MAX_ROWS]:
        lines.append(f"- fastener {i.fastener_id}: {i.kind}: {i.detail}")
    return "\n".join(lines)


class ReviewTab:
    """Statistics over every annotator's labels (refreshed on demand and after label writes)."""

    def __init__(self, session: Session) -> None:
        self.s = session
        g = session.gui
        self.md = g.add_markdown("_Press Refresh._")
        self.refresh_btn = g.add_button("Refresh", icon=viser.Icon.REFRESH, color="gray")
        self.refresh_btn.on_click(lambda e: self.refresh())

    def refresh(self) -> None:
        """Recompute agreement, statistics, disagreements and the sequence check."""
        st = self.s.ws.store
        self.md.content = review_markdown(
            ag.agreement(st), ag.annotator_stats(st), ag.conflicts(st), ag.sequence_check(st), len(ag.golden(st))
        )


__all__ = ["ReviewTab", "review_markdown"]
