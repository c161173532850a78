"""The robustness result as tables (terminal and Markdown) and learning-curve figures.

``robustness_table(result)``: method x world, fastener-grouped held-out RMSE in states (and
degrees) with each world's floor for the method's feature in brackets; ``cross_table``: trained
on one world, tested on another; ``learning_table``: held-out RMSE against labelled fasteners.
``write_robustness_report(result, DIR)`` writes ``robustness.md`` and ``learning_curves.png``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from cpd_viewer.atomic import atomic_path, write_text


def _f(x: Any, nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def _rmse(m: dict[str, Any]) -> float | None:
    return m["summary"]["rmse_states"]["mean"]


def robustness_rows(result: dict[str, Any]) -> tuple[list[str], list[str], dict[tuple[str, str], dict[str, Any]]]:
    """(methods, worlds, cells): the measured methods (not the floors) in result order."""
    worlds = list(result["worlds"])
    methods: list[str] = []
    for w in worlds:
        for m in result["worlds"][w]["methods"]:
            if not m.startswith("truth-") and m not in methods:
                methods.append(m)
    cells = {
        (m, w): result["worlds"][w]["methods"][m]
        for w in worlds
        for m in methods
        if m in result["worlds"][w]["methods"]
    }
    return methods, worlds, cells


def robustness_markdown_table(result: dict[str, Any]) -> str:
    """Markdown: method x world, 'RMSE states [floor]' (degrees below)."""
    methods, worlds, cells = robustness_rows(result)
    head = "| method | " + " | ".join(worlds) + " |"
    sep = "|---|" + "---:|" * len(worlds)
    rows = [head, sep]
    for m in methods:
        out = []
        for w in worlds:
            c = cells.get((m, w))
            if c is None:
                out.append("-")
                continue
            fl = c.get("floor_rmse_states")
            big = c.get("big_errors", {})
            warn = f" ({big['unflagged']} unflagged > 2 states)" if big.get("unflagged") else ""
            out.append(f"{_f(_rmse(c))} [{_f(fl)}]{warn}")
        rows.append(f"| {m} | " + " | ".join(out) + " |")
    return "\n".join(rows)


def big_errors_markdown_table(result: dict[str, Any]) -> str:
    """Markdown: method x world, 'predictions > 2 states off / those with no flag', and per
    world the predictions flagged (scan plausibility, low-confidence model, ambiguous value,
    novel scan, unbounded model)."""
    methods, worlds, cells = robustness_rows(result)
    rows = ["| method | " + " | ".join(worlds) + " |", "|---|" + "---:|" * len(worlds)]
    for m in methods:
        out = []
        for w in worlds:
            big = (cells.get((m, w)) or {}).get("big_errors")
            if not big:
                out.append("-")
                continue
            n_pred = (cells[(m, w)].get("pooled") or {}).get("n") or 0
            flags = [
                ("scan", big.get("n_flagged_predictions", 0)),
                ("low-conf", big.get("n_low_confidence_predictions", 0)),
                ("ambiguous", big.get("n_ambiguous_predictions", 0)),
                ("novel", big.get("n_novel_predictions", 0)),
                ("unbounded", big.get("n_unbounded_predictions", 0)),
            ]
            shown = ", ".join(f"{k} {v}" for k, v in flags if v)
            out.append(f"{big['n']} / **{big['unflagged']}**" + (f" ({shown} of {n_pred})" if shown else ""))
        rows.append(f"| {m} | " + " | ".join(out) + " |")
    return "\n".join(rows)


def cross_markdown_table(result: dict[str, Any]) -> str:
    """Markdown: train world -> test world, RMSE states per method."""
    if not result.get("cross"):
        return ""
    methods: list[str] = []
    for row in result["cross"]:
        for m in row["methods"]:
            if m not in methods:
                methods.append(m)
    rows = [
        "| method | " + " | ".join(f"{r['train']} -> {r['test']}" for r in result["cross"]) + " |",
        "|---|" + "---:|" * len(result["cross"]),
    ]
    for m in methods:
        vals = []
        for r in result["cross"]:
            c = r["methods"].get(m, {})
            if "metrics" not in c:
                vals.append("skipped")
                continue
            big = c.get("big_errors") or {}
            warn = f" ({big['unflagged']} unflagged > 2 states)" if big.get("unflagged") else ""
            vals.append(_f(c["metrics"].get("rmse_states")) + warn)
        rows.append(f"| {m} | " + " | ".join(vals) + " |")
    return "\n".join(rows)


def learning_markdown_table(result: dict[str, Any]) -> str:
    """Markdown: per world and method, held-out RMSE (states) per number of labelled fasteners,
    the 2-sigma coverage at the largest size, and the fasteners needed for the targets."""
    lines: list[str] = []
    for w, wr in result["worlds"].items():
        curves = wr.get("learning") or {}
        if not curves:
            continue
        sizes = sorted({int(n) for c in curves.values() for n in c["points"]})
        lines.append(f"**{w}**\n")
        lines.append(
            "| method | " + " | ".join(f"{n}" for n in sizes) + " | 2-sigma coverage | fasteners for 0.2 / 0.1 states |"
        )
        lines.append("|---|" + "---:|" * len(sizes) + "---:|---:|")
        for m, c in curves.items():
            pts = c["points"]
            cov = pts[str(max(int(n) for n in pts))].get("coverage_2sigma") if pts else None
            need = c.get("fasteners_for", {})

            def nf(t: str, need: dict = need) -> str:
                d = need.get(t) or {}
                return "-" if d.get("n") is None else (f"{d['n']}" + ("*" if d.get("how") == "extrapolated" else ""))

            lines.append(
                f"| {m} | "
                + " | ".join(_f(pts.get(str(n), {}).get("rmse_states_mean")) for n in sizes)
                + f" | {_f(cov, 2)} | {nf('0.2')} / {nf('0.1')} |"
            )
        lines.append("")
    return "\n".join(lines)


def format_robustness(result: dict[str, Any]) -> str:
    """The terminal summary."""
    parts = [
        "held-out RMSE in states [floor: the same regression on a perfect measurement of the feature]",
        robustness_markdown_table(result),
    ]
    if result.get("cross"):
        parts += ["", "trained on one world, tested on another (RMSE states):", cross_markdown_table(result)]
    lt = learning_markdown_table(result)
    if lt:
        parts += ["", "learning curves: held-out RMSE (states) vs labelled fasteners", lt]
    return "\n".join(parts)


def _learning_figure(result: dict[str, Any], path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    worlds = [w for w, wr in result["worlds"].items() if wr.get("learning")]
    if not worlds:
        return None
    fig, axes = plt.subplots(1, len(worlds), figsize=(4.2 * len(worlds), 3.6), squeeze=False, sharey=True)
    for ax, w in zip(axes[0], worlds, strict=True):
        for m, c in result["worlds"][w]["learning"].items():
            ns = sorted(int(n) for n in c["points"])
            mean = [c["points"][str(n)]["rmse_states_mean"] for n in ns]
            sd = [c["points"][str(n)]["rmse_states_std"] for n in ns]
            ax.errorbar(ns, mean, yerr=sd, marker="o", ms=3, capsize=2, label=m)
        ax.set_xscale("log")
        ax.set_xlabel("labelled fasteners")
        ax.set_title(w)
        ax.axhline(0.2, color="grey", lw=0.6, ls="--")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("held-out RMSE (states)")
    axes[0][-1].legend(fontsize=7)
    try:
        fig.tight_layout()
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return path


def write_robustness_report(result: dict[str, Any], out_dir: str | os.PathLike[str]) -> Path:
    """``robustness.md`` (+ ``learning_curves.png``) in ``out_dir``; returns the Markdown path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig = _learning_figure(result, out / "learning_curves.png")
    ws = result["worlds"]
    lines = [
        "# Robustness: every method on several synthetic worlds, next to its floor",
        "",
        f"Command: `{result.get('command', '')}`  ",
        f"Commit: `{result.get('commit', '')}`"
        + (" (dirty)" if result.get("dirty") else "")
        + f"; created {result.get('created_at', '')}  ",
        f"Machine: {result.get('machine', {}).get('cpu', '?')}, {result.get('machine', {}).get('cores', '?')} cores",
        "",
        "## Worlds",
        "",
    ]
    for w, wr in ws.items():
        d = wr["world"]
        lines.append(
            f"- **{w}** ({wr['dataset'].get('n_scans')} scans, {wr['dataset'].get('n_fasteners')} fasteners; "
            f"template {wr['template']}): fastener {d['fastener'] or 'defaults'}; scanner {d['scanner'] or 'defaults'}"
        )
    lines += [
        "",
        "## Held-out RMSE (states) [floor]",
        "",
        "Fastener-grouped held-out splits; in brackets the floor: the same regression on a perfect "
        "measurement of the method's feature (synthetic truth). 'unflagged > 2 states': predictions more "
        "than two states off that carried no flag (below).",
        "",
        robustness_markdown_table(result),
        "",
    ]
    lines += [
        "## Big errors and their flags",
        "",
        "Predictions more than two states off / **those that carried no flag** (a confident wrong "
        "number); in brackets how many of the method's held-out predictions carried each flag: a "
        "scan plausibility check (`scan`), a model that cannot tell neighbouring states apart "
        "(`low-conf`), a feature value the training set saw at states far apart (`ambiguous`), a scan "
        "unlike every training scan (`novel`), a model whose own cross-validation bounds its worst "
        "error on an unseen fastener above two states (`unbounded`, `cpd_viewer/evaluation/error_bound.py`).",
        "",
        big_errors_markdown_table(result),
        "",
    ]
    if result.get("cross"):
        lines += ["## Trained on one world, tested on another (RMSE states)", "", cross_markdown_table(result), ""]
    lt = learning_markdown_table(result)
    if lt:
        lines += [
            "## Learning curves",
            "",
            "Held-out RMSE (states) against the number of labelled fasteners "
            "(mean over repetitions); 2-sigma coverage: share of held-out predictions within twice the "
            "regressor's stated uncertainty (its inner-CV RMSE); * extrapolated.",
            "",
            lt,
        ]
        if fig is not None:
            lines += [f"![learning curves]({fig.name})", ""]
    return write_text(out / "robustness.md", "\n".join(lines) + "\n")


__all__ = [
    "cross_markdown_table",
    "format_robustness",
    "learning_markdown_table",
    "robustness_markdown_table",
    "write_robustness_report",
]
