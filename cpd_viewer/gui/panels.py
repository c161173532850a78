"""Panel contents: Markdown and HTML built from results and store records (text only, no viser).

Kept apart from the app so they can be tested as plain strings and reused in exports.
"""

from __future__ import annotations

import html
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from cpd_viewer.evaluation.error_bound import BIG_ERROR_STATES
from cpd_viewer.gui.draw import LAYERS, Layer
from cpd_viewer.pipeline import STAGES, PipelineResult
from cpd_viewer.store import ANGLES_DEG, Counts, FlagEvent, LabelEvent, ModelRecord, ScanRow, nearest_state_deg

STATUS_ICON = {"pass": "✓ pass", "warn": "⚠ warn", "fail": "✗ FAIL", "skipped": "– skipped"}
STATUS_COLOR = {"pass": "#2b8a3e", "warn": "#e67700", "fail": "#c92a2a", "skipped": "#868e96"}

# The metrics worth a column per stage (the rest are in the details table).
KEY_METRICS = {
    "preprocess": ("n_input", "n_roi", "n_flying", "n_kept"),
    "registration": ("fitness", "rmse_mm", "iterations", "converged", "correction_deg", "correction_mm"),
    "crop": ("rod_points", "rod_points_full", "bolt_top_points", "n_isolated", "removed"),
    "normals": ("k", "median_surface_variation", "consistency", "facing_camera", "flipped_fraction"),
    "centerline": ("n_points", "n_outliers", "outlier_fraction", "refine_median_change_deg"),
    "plane": ("n_inliers", "inlier_fraction", "rms_mm", "tilt_deg"),
    "features": ("p", "n_centerline", "min_mm", "median_mm", "max_mm"),
}


def fmt(v: Any) -> str:
    """A compact human number."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "n/a"
        if v == 0:
            return "0"
        a = abs(v)
        return f"{v:.3f}" if 0.01 <= a < 1000 else f"{v:.3g}"
    if isinstance(v, Mapping):
        return ", ".join(f"{k} {fmt(x)}" for k, x in v.items())
    return html.escape(str(v))


def _md_cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def diagnostics_markdown(res: PipelineResult | None) -> str:
    """The per-stage pass/warn/fail table with times and key metrics, then the messages."""
    if res is None:
        return "_No pipeline run yet._"
    status = res.stage_status()
    lines = ["| stage | status | ms | key metrics |", "|---|---|---:|---|"]
    msgs: list[str] = []
    for stage in STAGES:
        r = getattr(res, stage)
        t = res.timings_ms.get(stage)
        reused = stage in res.reused
        ms = "reused" if reused else ("" if t is None or r is None else f"{t:.1f}")
        metrics = ""
        if r is not None:
            m = r.diagnostics.metrics
            metrics = "; ".join(f"{k.replace('_', ' ')} {fmt(m[k])}" for k in KEY_METRICS.get(stage, ()) if k in m)
            msgs += [f"- **{stage}** ({r.diagnostics.status}): {_md_cell(msg)}" for msg in r.diagnostics.messages]
        lines.append(f"| {stage} | {STATUS_ICON[status[stage]]} | {ms} | {_md_cell(metrics)} |")
    total = res.timings_ms.get("total", sum(v for k, v in res.timings_ms.items() if k != "total"))
    head = (
        f"**{'OK' if res.ok else 'FAILED at ' + str(res.failed_stage)}** · config `{res.config_hash}` · "
        f"{total:.1f} ms (k={res.config.normals.k}, p={res.config.features.p})"
    )
    out = head + "\n\n" + "\n".join(lines)
    if res.error:
        out += f"\n\n**Error:** {_md_cell(res.error)}"
    if msgs:
        out += "\n\n" + "\n".join(msgs)
    return out


def stage_details_markdown(res: PipelineResult | None, stage: str) -> str:
    """Every metric of one stage as a two-column table."""
    if res is None or getattr(res, stage, None) is None:
        return f"_{stage}: not run._"
    d = getattr(res, stage).diagnostics
    rows = [f"| {k.replace('_', ' ')} | {_md_cell(fmt(v))} |" for k, v in d.metrics.items()]
    return f"**{stage}**: {STATUS_ICON[d.status]}\n\n| metric | value |\n|---|---|\n" + "\n".join(rows)


def legend_html(
    visible: Mapping[str, bool], counts: Mapping[str, tuple[int, int]], layers: Sequence[Layer] = LAYERS
) -> str:
    """Colour swatches with each layer's name and point count; hidden layers are dimmed."""
    rows = []
    for layer in layers:
        r, g, b = layer.color
        n = counts.get(layer.key)
        cnt = ""
        if n is not None:
            shown, total = n
            cnt = f"{shown:,}" if shown == total else f"{shown:,} of {total:,}"
        op = "1" if visible.get(layer.key, layer.visible) else "0.4"
        rows.append(
            f'<div style="display:flex;align-items:center;gap:6px;opacity:{op};font-size:12px;line-height:18px">'
            f'<span style="display:inline-block;width:12px;height:12px;border-radius:3px;flex:none;'
            f'background:rgb({r},{g},{b});border:1px solid rgba(0,0,0,.25)"></span>'
            f'<span style="flex:1" title="{html.escape(layer.description)}">{html.escape(layer.label)}</span>'
            f'<span style="color:#666;font-variant-numeric:tabular-nums">{cnt}</span></div>'
        )
    return '<div style="padding:2px 0">' + "".join(rows) + "</div>"


def counts_markdown(
    c: Counts, *, position: tuple[int, int] | None = None, filter_name: str = "", hint: str = ""
) -> str:
    """Progress and per-state counts of the whole workspace, the position in the filter, and a
    hint when the filter is empty for a reason the user can fix."""
    pct = 100.0 * c.labelled / c.total if c.total else 0.0
    head = f"**{c.labelled:,} / {c.total:,} labelled** ({pct:.0f} %) · {c.unlabelled:,} to go"
    if c.flagged:
        head += f" · {c.flagged} flagged"
    if c.stage_failed:
        head += f" · {c.stage_failed} failed a stage"
    states = " | ".join(f"{a}°" for a in ANGLES_DEG)
    vals = " | ".join(str(c.per_state[a]) for a in ANGLES_DEG)
    table = f"| {states} |\n|{'---:|' * len(ANGLES_DEG)}\n| {vals} |"
    pos = ""
    if position is not None:
        i, n = position
        pos = (
            f"\n\nScan **{i} of {n}** in _{filter_name}_"
            if n
            else f"\n\n_No scans match {filter_name}{f' ({hint})' if hint else ''}._"
        )
    return head + "\n\n" + table + pos


def scan_title(row: ScanRow) -> str:
    """One line for the scan dropdown: ``#12 f03_t090_r1.ply · 90° tighten``."""
    name = row.scan.path.rsplit("/", 1)[-1]
    lab = f" · {row.label.angle_deg}° {row.label.direction}" if row.label else " · unlabelled"
    flag = " ⚑" if row.flags else ""
    fail = " ✗" if row.failed_stage else ""
    return f"#{row.scan.id} {name}{lab}{flag}{fail}"


def scan_info_markdown(row: ScanRow | None, n_points: int | None = None, units: str | None = None) -> str:
    if row is None:
        return "_No scan selected._"
    s = row.scan
    bits = [f"**#{s.id}** `{html.escape(s.path)}`"]
    if s.fastener_id:
        bits.append(f"fastener **{html.escape(s.fastener_id)}**")
    if n_points is not None:
        bits.append(f"{n_points:,} points")
    if units:
        bits.append(html.escape(units))
    out = " · ".join(bits)
    if row.label:
        out += (
            f"\n\nLabel: **{row.label.angle_deg}° ({row.label.direction})**, state {row.label.state}, "
            f"by {html.escape(row.label.annotator)}"
        )
    else:
        out += "\n\nLabel: _none yet_"
    if row.flags:
        out += " · flags: " + ", ".join(f"**{f}**" for f in row.flags)
    if row.failed_stage:
        out += f"\n\nPipeline failed at **{row.failed_stage}**: {_md_cell(row.failure_message or '')}"
    return out


def suggestion_markdown(
    angle_deg: float | None,
    std_deg: float | None,
    version: int | None,
    *,
    hidden: bool,
    reason: str = "",
    relative_to: int | None = None,
    relative_model: bool = False,
    flags: tuple[str, ...] = (),
) -> str:
    """The model's estimate as an annotator reads it: the nearest state with its hotkey, the angle
    clipped to the 0-270 degree scale, the uncertainty in states (the ensemble spread / 45 deg),
    whether it is relative to the fastener's reference scan or absolute, and a warning line per
    flag (an ambiguous feature value, a scan unlike the training set)."""
    if version is None:
        return "_No model yet: label a few scans per state, then Retrain._"
    if hidden:
        return f"Model v{version}: suggestion hidden (blind mode) until you label."
    if angle_deg is None or not math.isfinite(angle_deg):
        return f"Model v{version}: no suggestion for this scan{(' (' + reason + ')') if reason else ''}."
    kind = (
        f" · _relative to reference #{relative_to}_"
        if relative_to is not None
        else (" · _absolute_" if not relative_model else "")
    )
    lo, hi = ANGLES_DEG[0], ANGLES_DEG[-1]
    shown = min(max(float(angle_deg), lo), hi)
    key = ANGLES_DEG.index(nearest_state_deg(shown))
    unc = f" ± {std_deg / 45.0:.2f} states" if std_deg is not None else ""
    return (
        f"Model v{version} suggests **{ANGLES_DEG[key]}° (key {key})** · estimate {shown:.0f}°{unc}"
        + (" (at the end of the scale)" if shown != float(angle_deg) else "")
        + kind
        + "".join(f"\n\n⚠ **Check by eye**: {html.escape(f)}" for f in flags)
    )


def reference_markdown(fastener_id: str | None, ref: Any, scan_id: int | None, relative_model: bool) -> str:
    """The shown scan's fastener reference (the reference-relative feature sets need one)."""
    if not fastener_id:
        return "_This scan has no fastener id: no reference possible._"
    if ref is None:
        need = " **The model is reference-relative: mark one** (a scan of known state)." if relative_model else ""
        return f"Fastener **{html.escape(fastener_id)}** has no reference scan.{need}"
    this = " (this scan)" if ref.scan_id == scan_id else ""
    return (
        f"Fastener **{html.escape(fastener_id)}**: reference scan #{ref.scan_id}{this} at {ref.angle_deg:.0f}° "
        f"(set by {html.escape(ref.annotator)})"
    )


def learning_markdown(curve: dict[str, Any] | None, text: str) -> str:
    """The learning curve as a small table (held-out RMSE per number of labelled fasteners) and
    how many more fasteners a target needs."""
    if not curve or not curve.get("points"):
        return f"_{text}_"
    pts = curve["points"]
    ns = sorted(int(n) for n in pts)
    head = "| labelled fasteners | " + " | ".join(str(n) for n in ns) + " |"
    sep = "|---|" + "---:|" * len(ns)
    row = "| held-out RMSE (states) | " + " | ".join(f"{pts[str(n)]['rmse_states_mean']:.2f}" for n in ns) + " |"
    return f"{head}\n{sep}\n{row}\n\n**{text}**"


def history_markdown(labels: Iterable[LabelEvent], flags: Iterable[FlagEvent]) -> str:
    """The scan's label and flag events, newest first."""
    events: list[tuple[str, str]] = []
    for e in labels:
        when = e.created_at.replace("T", " ")[:19]
        if e.kind == "retract":
            what = f"undo of #{e.retracts} ({e.angle_deg}°)"
        else:
            sug = ""
            if e.suggestion_deg is not None:
                sug = f", model v{e.model_version} said {e.suggestion_deg:.0f}°" + (" (blind)" if e.blind else "")
            what = f"**{e.angle_deg}° {e.direction}**{sug}" + (f" — {_md_cell(e.note)}" if e.note else "")
        events.append((e.created_at, f"| {when} | {html.escape(e.annotator)} | {what} |"))
    for f in flags:
        when = f.created_at.replace("T", " ")[:19]
        what = (
            f"flag **{f.flag}**"
            + (f" ({f.clears})" if f.clears else "")
            + (f": {_md_cell(f.reason)}" if f.reason else "")
        )
        events.append((f.created_at, f"| {when} | {html.escape(f.annotator)} | {what} |"))
    if not events:
        return "_No label history._"
    events.sort(key=lambda t: t[0], reverse=True)
    return "| time (UTC) | who | event |\n|---|---|---|\n" + "\n".join(r for _, r in events[:12])


def model_markdown(rec: ModelRecord | None) -> str:
    if rec is None:
        return "_No model trained yet._"
    m = rec.metrics or {}
    cv = m.get("cv") or {}
    excl = m.get("excluded") or 0
    lines = [
        f"**Model v{rec.version}** · {rec.created_at.replace('T', ' ')[:19]} UTC · {rec.n_labels} labels"
        + (f" ({excl} labelled scans left out: pipeline failed or no features)" if excl else "")
        + f" · {m.get('n_fasteners', '?')} fasteners · trainer {rec.trainer}"
    ]
    if cv:
        lines.append(
            f"\n| fastener-grouped CV ({m.get('cv_folds', '?')} folds) | value |\n|---|---:|\n"
            f"| RMSE degrees | {fmt(cv.get('rmse_deg'))} |\n| RMSE states | {fmt(cv.get('rmse_states'))} |\n"
            f"| RMSE bolt travel mm | {fmt(cv.get('rmse_mm'))} |\n| within half a state | "
            f"{fmt(100 * cv['within_half_state']) + ' %' if cv.get('within_half_state') is not None else 'n/a'} |"
        )
        b = m.get("error_bound_deg")
        if isinstance(b, (int, float)):
            lines[-1] += f"\n| worst error on an unseen fastener (bound), states | {fmt(b / 45.0)} |"
            if b > BIG_ERROR_STATES * 45.0:
                lines.append(
                    "\n⚠ **Unbounded**: a fastener this model has not seen could be off by more than two states; "
                    "every suggestion says so. Label more fasteners."
                )
    else:
        lines.append("\n_No cross-validation (needs labels from at least 2 fasteners)._")
    return "\n".join(lines)


def model_option(rec: ModelRecord, feature_set: str) -> str:
    cv = (rec.metrics or {}).get("cv") or {}
    r = cv.get("rmse_deg")
    return f"v{rec.version} · {feature_set} · {rec.n_labels} labels" + (
        f" · CV {r:.1f}°" if isinstance(r, (int, float)) else ""
    )


def feature_set_markdown(name: str) -> str:
    """One line on what the model's feature set is."""
    from cpd_viewer.workspace import FEATURE_SET_INFO

    return f"_Model inputs: **{name}**, {FEATURE_SET_INFO.get(name, '?')}._"


def no_model_markdown(feature_set: str, n_registered: int) -> str:
    """The model panel when no registered model serves the workspace's feature set and config."""
    if not n_registered:
        return "_No model trained yet._"
    return (
        f"_No model for feature set **{feature_set}** under this pipeline config yet "
        f"({n_registered} other version(s) registered): press Retrain, or switch the feature set back._"
    )
