"""Reports of an evaluation or a sweep: Markdown + PNG figures (matplotlib, Agg), from the JSON.

Every number and figure comes from the result dict the command produced (the ``--json``
schema of ``cpd_viewer.evaluation.evaluate``), so a report can be regenerated from its JSON.
Files are written to temporary names and renamed into place.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cpd_viewer.atomic import atomic_path, write_text
from cpd_viewer.evaluation.evaluate import PAPER_TABLE3_STATES
from cpd_viewer.provenance import git_info as git_info

ANGLES = (0, 45, 90, 135, 180, 225, 270)
COLORS = {"cpd": "#1f77b4", "icp": "#d62728", "gap": "#2ca02c", "centerline-icp": "#ff7f0e"}


# -- provenance -----------------------------------------------------------------------------------


def machine_info() -> dict[str, Any]:
    """CPU model, cores, RAM, Python, platform, load average and library versions."""
    from cpd_viewer.provenance import machine_info as _machine_info

    return _machine_info(("numpy", "scipy", "torch", "open3d", "matplotlib"))


# -- atomic writes --------------------------------------------------------------------------------


def write_text_atomic(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (``cpd_viewer.atomic``)."""
    return write_text(path, text)


def _save_fig(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    try:
        fig.tight_layout()
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    finally:
        plt.close(fig)
    return path


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _color(name: str, i: int) -> str:
    return COLORS.get(name, f"C{(i + 4) % 10}")


# -- figures --------------------------------------------------------------------------------------


def _rows(m: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    return m["predictions"]["columns"], m["predictions"]["rows"]


def fig_rmse_per_repetition(result: dict[str, Any], path: Path) -> Path:
    """The paper's Fig. 17a: RMSE (states) of every repetition, one line per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 4))
    for i, (name, m) in enumerate(result["methods"].items()):
        reps = [r for r in m["repetitions"] if r["metrics"]["n"]]
        ax.plot(
            [r["rep"] + 1 for r in reps],
            [r["metrics"]["rmse_states"] for r in reps],
            "o-",
            label=name,
            color=_color(name, i),
        )
    ax.set_xlabel("repetition (train/test split)")
    ax.set_ylabel("RMSE (states)")
    ax.set_title("RMSE per repetition (held-out fasteners)")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save_fig(fig, path)


def fig_per_state(result: dict[str, Any], path: Path) -> Path:
    """The paper's Fig. 17b: RMSE per tightness state, mean +- std over repetitions."""
    plt = _plt()
    names = list(result["methods"])
    fig, ax = plt.subplots(figsize=(8.5, 4))
    w = 0.8 / max(1, len(names))
    for i, name in enumerate(names):
        ps = result["methods"][name]["per_state"]
        mean = [s["rmse_states_mean"] if s["rmse_states_mean"] is not None else np.nan for s in ps]
        std = [s["rmse_states_std"] if s["rmse_states_std"] is not None else 0.0 for s in ps]
        x = np.arange(len(ps)) + (i - (len(names) - 1) / 2) * w
        ax.bar(x, mean, w, yerr=std, capsize=2, label=name, color=_color(name, i), alpha=0.85)
    ax.set_xticks(np.arange(7), [f"{s}\n{a} deg" for s, a in zip(range(1, 8), ANGLES, strict=True)])
    ax.set_xlabel("state")
    ax.set_ylabel("RMSE (states)")
    ax.set_title("RMSE per state (mean +- std over repetitions)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    return _save_fig(fig, path)


def fig_best_worst(result: dict[str, Any], name: str, path: Path) -> Path:
    """The paper's Fig. 18: predicted and true state of the test scans, best and worst repetition."""
    plt = _plt()
    m = result["methods"][name]
    cols, rows = _rows(m)
    c = {k: i for i, k in enumerate(cols)}
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), sharey=True)
    for ax, key in zip(axes, ("best_repetition", "worst_repetition"), strict=True):
        rep = m["summary"].get(key)
        sel = [r for r in rows if r[c["rep"]] == rep]
        true = np.array([r[c["angle_deg"]] for r in sel]) / 45 + 1
        pred = np.array([r[c["pred_deg"]] for r in sel]) / 45 + 1
        x = np.arange(len(sel))
        ax.plot(x, true, "-", color="k", lw=1, label="true state")
        ax.plot(x, pred, ".", color=_color(name, 0), ms=4, label="predicted")
        rmse = float(np.sqrt(np.mean((pred - true) ** 2))) if len(sel) else float("nan")
        fs = ", ".join(next((r["test_fasteners"] for r in m["repetitions"] if r["rep"] == rep), []))
        ax.set_title(
            f"{name}: {key.split('_')[0]} repetition {rep if rep is None else rep + 1} "
            f"(RMSE {rmse:.3f} states)\ntest fasteners {fs}",
            fontsize=9,
        )
        ax.set_xlabel("test scan (fastener by fastener, acquisition order)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("state")
    axes[0].legend(loc="upper left", fontsize=8)
    return _save_fig(fig, path)


def fig_residual_direction(result: dict[str, Any], path: Path) -> Path:
    """Residuals (states) per state, tightening vs loosening, one panel per method."""
    plt = _plt()
    names = list(result["methods"])
    fig, axes = plt.subplots(len(names), 1, figsize=(8.5, 2.6 * len(names)), squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=True):
        cols, rows = _rows(result["methods"][name])
        c = {k: i for i, k in enumerate(cols)}
        data, pos, colors = [], [], []
        for j, a in enumerate(ANGLES):
            for k, (d, col) in enumerate((("tighten", "#4c72b0"), ("loosen", "#dd8452"))):
                res = [
                    (r[c["pred_deg"]] - r[c["angle_deg"]]) / 45
                    for r in rows
                    if r[c["angle_deg"]] == a and r[c["direction"]] == d
                ]
                data.append(res if res else [np.nan])
                pos.append(j + (k - 0.5) * 0.35)
                colors.append(col)
        bp = ax.boxplot(data, positions=pos, widths=0.3, patch_artist=True, showfliers=False)
        for patch, col in zip(bp["boxes"], colors, strict=True):
            patch.set_facecolor(col)
            patch.set_alpha(0.7)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(range(7), [f"{s}" for s in range(1, 8)])
        ax.set_ylabel("residual (states)")
        ax.set_title(f"{name}: residual vs state, tightening (blue) / loosening (orange)", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[-1, 0].set_xlabel("state")
    return _save_fig(fig, path)


def fig_parity(result: dict[str, Any], path: Path) -> Path:
    """Predicted vs true angle of all test predictions (all repetitions), one panel per method."""
    plt = _plt()
    names = list(result["methods"])
    fig, axes = plt.subplots(1, len(names), figsize=(3.4 * len(names), 3.4), squeeze=False, sharey=True)
    rng = np.random.default_rng(0)
    for i, (ax, name) in enumerate(zip(axes[0], names, strict=True)):
        cols, rows = _rows(result["methods"][name])
        c = {k: j for j, k in enumerate(cols)}
        t = np.array([r[c["angle_deg"]] for r in rows], float)
        p = np.array([r[c["pred_deg"]] for r in rows], float)
        ax.scatter(t + rng.uniform(-6, 6, len(t)), p, s=3, alpha=0.3, color=_color(name, i))
        ax.plot([-20, 290], [-20, 290], "k--", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("true angle (deg)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("predicted angle (deg)")
    return _save_fig(fig, path)


# -- markdown -------------------------------------------------------------------------------------


def _f(x: Any, nd: int = 4) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def _pm(s: dict[str, Any], nd: int = 4) -> str:
    return f"{_f(s.get('mean'), nd)} +- {_f(s.get('std'), nd)}"


def _provenance_md(result: dict[str, Any]) -> list[str]:
    mach = result.get("machine", {})
    ds = result.get("dataset", {})
    git = f"`{result.get('commit', '?')}`" + (" (working tree had uncommitted changes)" if result.get("dirty") else "")
    return [
        f"- command: `{result.get('command', '?')}`",
        f"- created: {result.get('created_at', '?')}; cpd_viewer {result.get('cpd_viewer_version', '?')}; commit {git}",
        f"- dataset: {ds.get('kind')} "
        + (
            f"`{ds.get('synth')}` seed {ds.get('seed')} scale {ds.get('scale')} "
            f"({'x'.join(map(str, ds.get('image_px', [])))} px)"
            if ds.get("kind") == "synth-virtual"
            else f"`{ds.get('manifest', '')}`"
        )
        + f": {ds.get('n_scans')} scans of {ds.get('n_fasteners')} fasteners",
        f"- pipeline config `{result.get('config_hash', '?')}` (full config in the JSON)",
        f"- machine: {mach.get('cpu', '?')}, {mach.get('cores', '?')} cores, {mach.get('ram_gib', '?')} GiB, "
        f"Python {mach.get('python', '?')}, {mach.get('platform', '?')}; load average at start {mach.get('loadavg')}",
    ]


def evaluation_markdown(result: dict[str, Any], figures: dict[str, str]) -> str:
    """The report's Markdown text (``figures``: figure key -> file name)."""
    proto = result["protocol"]
    L = ["# CPD evaluation report", ""]
    L += _provenance_md(result)
    split = {
        "holdout": f"fastener-grouped holdout: {proto['n_test_fasteners']} test fasteners x "
        f"{proto['repetitions']} repetitions",
        "lofo": f"leave one fastener out ({proto['repetitions']} folds)",
        "kfold": f"grouped {proto['k_folds']}-fold",
    }[proto["split"]]
    reg = result.get("regression", {})
    L += [
        f"- protocol: {split}, seed {proto['seed']}; every method uses the same splits; labels are the nominal angles",
        f"- regression: net n={reg.get('hidden')} sigmoid, trainer {reg.get('trainer')}"
        f"{', ensemble of ' + str(reg.get('members')) if reg.get('members', 1) > 1 else ''}; "
        "scalar baselines: best of "
        f"{', '.join(reg.get('scalar_candidates', []))} by {reg.get('inner_folds')}-fold grouped CV "
        "on the training fasteners",
        "",
    ]
    L += [
        "## RMSE per method (held-out fasteners)",
        "",
        "| method | RMSE states (mean +- std) | best rep | worst rep | RMSE deg | RMSE mm (bolt travel) "
        "| pooled states | vs true angle (states) | paper Table 4 | scans used / failed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in result["methods"].items():
        s = m["summary"]
        reps = {r["rep"]: r for r in m["repetitions"]}
        best = reps.get(s.get("best_repetition"), {}).get("metrics", {}).get("rmse_states")
        worst = reps.get(s.get("worst_repetition"), {}).get("metrics", {}).get("rmse_states")
        pt = m.get("pooled_vs_true_angle") or {}
        paper = m.get("paper_rmse_states")
        L.append(
            f"| {name} | {_pm(s['rmse_states'])} | {_f(best)} | {_f(worst)} | {_pm(s['rmse_deg'], 2)} | "
            f"{_pm(s['rmse_mm'], 4)} | {_f(m['pooled']['rmse_states'])} | {_f(pt.get('rmse_states'))} | "
            f"{_f(paper) if paper is not None else '-'} | {m['n_scans_valid']} / {m['n_scans_failed']} |"
        )
    L += [
        "",
        "States = degrees / 45 (the paper's unit); mm = thread pitch x degrees / 360. 'pooled' is the RMSE of "
        "all test predictions of all repetitions together; 'vs true angle' scores the same predictions against the "
        "synthetic truth (the label is the nominal angle, the bolt was set to within +-2.25 deg of it).",
        "The paper's Table 4 prints its figures with 'mm', but its CPD value (0.2196) is Table 3's state RMSE at "
        "p = 4000, k = 16 (0.2201): we read all four as states.",
        "",
    ]
    L += [
        "## RMSE per state (states, pooled over repetitions; mean +- std over repetitions in brackets)",
        "",
        "| state (angle) | " + " | ".join(result["methods"]) + " |",
        "|---" * (len(result["methods"]) + 1) + "|",
    ]
    for j, a in enumerate(ANGLES):
        cells = []
        for m in result["methods"].values():
            ps = m["per_state"][j]
            cells.append(
                f"{_f(ps['rmse_states_pooled'], 3)} ({_f(ps['rmse_states_mean'], 3)} +- {_f(ps['rmse_states_std'], 3)})"
            )
        L.append(f"| {j + 1} ({a} deg) | " + " | ".join(cells) + " |")
    L += [
        "",
        "## Tightening vs loosening (states, pooled; bias = mean(pred - true) in degrees)",
        "",
        "| method | tighten RMSE | tighten bias deg | loosen RMSE | loosen bias deg |",
        "|---|---|---|---|---|",
    ]
    for name, m in result["methods"].items():
        t, lo = m["per_direction"].get("tighten", {}), m["per_direction"].get("loosen", {})
        L.append(
            f"| {name} | {_f(t.get('rmse_states_pooled'))} | {_f(t.get('bias_deg_pooled'), 2)} | "
            f"{_f(lo.get('rmse_states_pooled'))} | {_f(lo.get('bias_deg_pooled'), 2)} |"
        )
    L += ["", "## Regressors chosen for the scalar baselines (per repetition)", ""]
    for name, m in result["methods"].items():
        chosen = Counter(
            r.get("regressor", {}).get("chosen") for r in m["repetitions"] if "chosen" in r.get("regressor", {})
        )
        if chosen:
            L.append(f"- {name}: " + ", ".join(f"{k} x{v}" for k, v in chosen.most_common()))
        else:
            kinds = Counter(r.get("regressor", {}).get("model") for r in m["repetitions"])
            L.append(f"- {name}: " + ", ".join(f"{k} x{v}" for k, v in kinds.items()))
    ex = result.get("extraction", {})
    L += [
        "",
        "## Feature extraction",
        "",
        f"- {ex.get('n_scans')} scans, {ex.get('n_entries')} (scan, method) entries: "
        f"{ex.get('cached')} from the cache, "
        f"{ex.get('computed')} computed, {ex.get('failed_now')} failures recorded now, {ex.get('scans_loaded')} scans "
        f"generated/read, {ex.get('n_errors', 0)} unexpected errors; "
        f"{ex.get('seconds', 0):.1f} s on {ex.get('workers')} workers",
        "- median seconds per scan: " + ", ".join(f"{k} {v:.3f}" for k, v in (ex.get("timings_s") or {}).items()),
        "",
        "Excluded scans (pipeline or feature failures; never counted as zeros):",
        "",
    ]
    for name, m in result["methods"].items():
        f = m["failures"]
        L.append(f"- {name}: {f['count']} excluded" + (f" by stage {f['by_stage']}" if f["count"] else ""))
        for e in f["examples"][:3]:
            L.append(f"  - `{e}`")
    if figures:
        L += ["", "## Figures", ""]
        captions = {
            "rmse_per_repetition": "RMSE per repetition (the paper's Fig. 17a)",
            "per_state": "RMSE per state, mean +- std over repetitions (Fig. 17b)",
            "parity": "predicted vs true angle, all test predictions",
            "residual_direction": "residual vs state, tightening vs loosening",
        }
        for key, fn in figures.items():
            cap = captions.get(
                key, f"{key.replace('best_worst_', '')}: best and worst repetition (the paper's Fig. 18)"
            )
            L += [f"**{cap}**", "", f"![{key}]({fn})", ""]
    ps, ks = sorted({p for p, _ in PAPER_TABLE3_STATES}), sorted({k for _, k in PAPER_TABLE3_STATES})
    L += [
        "## The paper's Table 3 (CPD RMSE in states per p, k) for reference",
        "",
        "| k \\ p | " + " | ".join(str(p) for p in ps) + " |",
        "|---" * (len(ps) + 1) + "|",
    ]
    for k in ks:
        L.append(f"| {k} | " + " | ".join(f"{PAPER_TABLE3_STATES[(p, k)]:.4f}" for p in ps) + " |")
    L += ["", "Our grid on this dataset is in `sweep.md` when `cpd-viewer sweep` was run beside this report.", ""]
    L += [
        "## Reproduce",
        "",
        f"    {result.get('command', '')}",
        "",
        "The JSON written with `--json` holds every figure above and every prediction. Its schema "
        "(also the docstring of `cpd_viewer/evaluation/evaluate.py`):",
        "",
        *_schema_lines(),
        "",
    ]
    return "\n".join(L)


def _schema_lines() -> list[str]:
    from cpd_viewer.evaluation import evaluate

    doc = evaluate.__doc__ or ""
    start = doc.find("    {")
    end = doc.find("\n\n", start)
    block = doc[start : end if end > 0 else None]
    return [line for line in block.splitlines()]


def write_evaluation_report(
    result: dict[str, Any], out_dir: str | os.PathLike[str], progress: Callable[[str], None] | None = None
) -> Path:
    """Write ``report.md`` and its PNGs into ``out_dir``. Returns the report path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs: dict[str, str] = {}
    figs["rmse_per_repetition"] = fig_rmse_per_repetition(result, out / "rmse_per_repetition.png").name
    figs["per_state"] = fig_per_state(result, out / "per_state_rmse.png").name
    figs["parity"] = fig_parity(result, out / "pred_vs_true_all.png").name
    for name in result["methods"]:
        safe = name.replace("/", "_")
        figs[f"best_worst_{name}"] = fig_best_worst(result, name, out / f"pred_vs_true_best_worst_{safe}.png").name
    figs["residual_direction"] = fig_residual_direction(result, out / "residual_vs_direction.png").name
    return write_text_atomic(out / "report.md", evaluation_markdown(result, figs))


# -- sweep ----------------------------------------------------------------------------------------


def fig_sweep_heatmap(result: dict[str, Any], path: Path) -> Path:
    """RMSE (states) per (k, p) cell: ours, and the paper's Table 3 where it has the cell."""
    plt = _plt()
    ps, ks = result["grid"]["p"], result["grid"]["k"]
    ours = np.array([[result["cells"][f"{p},{k}"]["rmse_states"]["mean"] or np.nan for p in ps] for k in ks])
    paper = np.array([[PAPER_TABLE3_STATES.get((p, k), np.nan) for p in ps] for k in ks])
    panels = [("this run (synthetic)", ours)] + ([("paper Table 3", paper)] if np.isfinite(paper).any() else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.6), squeeze=False)
    for ax, (title, grid) in zip(axes[0], panels, strict=True):
        im = ax.imshow(grid, cmap="viridis_r", aspect="auto")
        for i in range(len(ks)):
            for j in range(len(ps)):
                if np.isfinite(grid[i, j]):
                    ax.text(j, i, f"{grid[i, j]:.3f}", ha="center", va="center", color="w", fontsize=9)
        ax.set_xticks(range(len(ps)), [str(p) for p in ps])
        ax.set_yticks(range(len(ks)), [str(k) for k in ks])
        ax.set_xlabel("p (features)")
        ax.set_ylabel("k (normals neighbours)")
        ax.set_title(f"CPD RMSE (states): {title}", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046)
    return _save_fig(fig, path)


def sweep_markdown(result: dict[str, Any], heatmap: str | None) -> str:
    """The sweep report's Markdown text."""
    ps, ks = result["grid"]["p"], result["grid"]["k"]
    proto = result["protocol"]
    L = ["# CPD parameter sweep (the paper's Table 3)", ""]
    L += _provenance_md(result)
    L += [
        f"- protocol: fastener-grouped {proto['split']}, {proto['n_test_fasteners']} test fasteners x "
        f"{proto['repetitions']} repetitions, seed {proto['seed']} (the same splits in every cell)",
        "",
        "RMSE (states), mean +- std over repetitions; paper's Table 3 in brackets:",
        "",
        "| k \\ p | " + " | ".join(str(p) for p in ps) + " |",
        "|---" * (len(ps) + 1) + "|",
    ]
    for k in ks:
        cells = []
        for p in ps:
            c = result["cells"][f"{p},{k}"]
            paper = PAPER_TABLE3_STATES.get((p, k))
            cells.append(f"{_pm(c['rmse_states'])}" + (f" ({paper:.4f})" if paper is not None else ""))
        L.append(f"| {k} | " + " | ".join(cells) + " |")
    best = min(
        result["cells"].items(),
        key=lambda kv: kv[1]["rmse_states"]["mean"] if kv[1]["rmse_states"]["mean"] is not None else np.inf,
    )
    L += ["", f"Best cell: p, k = {best[0]} ({_pm(best[1]['rmse_states'])} states).", ""]
    ex = result.get("extraction", {})
    L += [
        f"Extraction: {ex.get('cached')} entries from the cache, {ex.get('computed')} computed, "
        f"{ex.get('scans_loaded')} scans generated/read, {ex.get('seconds', 0):.1f} s. The cached CPD vector is the "
        "whole sorted distance profile, so every p is resampled from one pipeline run per k.",
        "",
    ]
    for k in ks:
        f = result["failures"].get(str(k), {})
        L.append(
            f"- k = {k}: {f.get('count', 0)} scans excluded"
            + (f" by stage {f.get('by_stage')}" if f.get("count") else "")
        )
    if heatmap:
        L += ["", f"![heat map]({heatmap})", ""]
    L += ["## Reproduce", "", f"    {result.get('command', '')}", ""]
    return "\n".join(L)


def write_sweep_report(result: dict[str, Any], out_dir: str | os.PathLike[str]) -> Path:
    """Write ``sweep.md`` and ``sweep_heatmap.png`` into ``out_dir``. Returns the report path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    hm = fig_sweep_heatmap(result, out / "sweep_heatmap.png").name
    return write_text_atomic(out / "sweep.md", sweep_markdown(result, hm))


__all__ = [
    "evaluation_markdown",
    "fig_best_worst",
    "fig_per_state",
    "fig_residual_direction",
    "fig_rmse_per_repetition",
    "fig_sweep_heatmap",
    "git_info",
    "machine_info",
    "sweep_markdown",
    "write_evaluation_report",
    "write_sweep_report",
    "write_text_atomic",
]
