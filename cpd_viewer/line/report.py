"""The maintenance report of one inspection: a CSV list and a readable static HTML page.

``write_report(store, inspection_id, out_dir)`` writes::

    OUT/maintenance.csv        the fasteners to act on, by position: re-tighten (loose or loosened),
                               inspect (the scan failed: which stage), re-scan (uncertain)
    OUT/fasteners.csv          every fastener of the inspection (estimate, change, alerts, action)
    OUT/fasteners.parquet      the same as Parquet
    OUT/index.html             one self-contained page (no network): counts, the line strip with
                               filters and zoom along the kilometres, state per km, the change
                               since the previous inspection, the maintenance table

Every file is written atomically. The page needs no server: clicking a mark on the strip
selects its row in the table (position, estimate, alerts, the scan file).
"""

from __future__ import annotations

import html
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from cpd_viewer.atomic import write_text

from .export import status_records, write_csv, write_parquet
from .status import FastenerStatus, Thresholds, fastener_statuses
from .strip import STATE_COLORS, change_svg, km_distribution_svg, strip_svg

if TYPE_CHECKING:
    from cpd_viewer.store import LabelStore

MAINTENANCE_COLUMNS: tuple[str, ...] = (
    "action", "alerts", "fastener", "line", "track", "km", "sleeper", "side", "position", "state", "angle_deg",
    "std_deg", "previous_state", "change_states", "failed_stage", "message", "flags", "scan_id", "scan",
)  # fmt: skip
"""Columns of ``maintenance.csv``."""
ACTION_ORDER: tuple[str, ...] = ("re-tighten", "inspect", "re-scan")


@dataclass
class ReportFiles:
    """What ``write_report`` wrote, and the counts on the page."""

    out_dir: Path
    files: list[Path] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    maintenance: int = 0
    """Rows of the maintenance list."""


def counts_of(statuses: list[FastenerStatus]) -> dict[str, int]:
    """Fasteners, tight, loose, failed, pending, uncertain, flagged, changed, and per alert."""
    c = {
        "fasteners": len(statuses),
        "tight": 0,
        "loose": 0,
        "failed": 0,
        "pending": 0,
        "uncertain": 0,
        "flagged": 0,
        "changed": 0,
        "loosened": 0,
        "turned-back": 0,
    }
    for s in statuses:
        if s.failed:
            c["failed"] += 1
        elif s.state is None:
            c["pending"] += 1
        elif s.loose:
            c["loose"] += 1
        else:
            c["tight"] += 1
        c["uncertain"] += s.uncertain
        c["flagged"] += s.flagged
        c["changed"] += s.changed
        c["loosened"] += "loosened" in s.alerts
        c["turned-back"] += "turned-back" in s.alerts
    return c


def maintenance_list(statuses: list[FastenerStatus]) -> list[FastenerStatus]:
    """The fasteners to act on, in line order (the statuses' order: by position)."""
    return [s for s in statuses if s.action is not None]


def write_report(
    store: LabelStore,
    inspection_id: str,
    out_dir: str | os.PathLike[str],
    *,
    thresholds: Thresholds | None = None,
    title: str | None = None,
) -> ReportFiles:
    """Write the maintenance report of an inspection (module docstring).

    Raises:
        StoreError: No such inspection.
    """
    th = thresholds or Thresholds()
    ins = store.get_inspection(inspection_id)
    statuses = fastener_statuses(store, inspection_id, th)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    recs = status_records(statuses, None if ins is None else ins.inspected_at)
    todo = maintenance_list(statuses)
    todo_recs = [r for r, s in zip(recs, statuses, strict=True) if s.action is not None]
    rep = ReportFiles(out, counts=counts_of(statuses), maintenance=len(todo))
    rep.files.append(write_csv(out / "maintenance.csv", todo_recs, MAINTENANCE_COLUMNS))
    rep.files.append(write_csv(out / "fasteners.csv", recs))
    rep.files.append(write_parquet(out / "fasteners.parquet", recs))
    prev = store.previous_inspection(inspection_id)
    page = render_html(
        statuses,
        inspection_id=inspection_id,
        inspected_at=None if ins is None else ins.inspected_at,
        previous=None if prev is None else prev.id,
        model=None if ins is None or ins.model_version is None else f"v{ins.model_version}",
        thresholds=th,
        title=title,
        store_root=store.path.parent,
    )
    rep.files.append(write_text(out / "index.html", page))
    return rep


_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:16px 24px;color:#222}
h1{font-size:20px;margin:0 0 4px} h2{font-size:16px;margin:22px 0 6px}
.meta{color:#555} .cards{display:flex;gap:10px;flex-wrap:wrap;margin:12px 0}
.card{border:1px solid #ddd;border-radius:6px;padding:6px 12px;min-width:90px}
.card b{display:block;font-size:20px} .filters label{margin-right:14px}
#strip .mark{cursor:pointer} #strip .mark.off{display:none} #strip .mark.sel rect{stroke:#06c;stroke-width:3}
table{border-collapse:collapse;margin-top:6px} th,td{border-bottom:1px solid #e5e5e5;padding:3px 8px;text-align:left}
th{background:#f4f4f4} td.pos{white-space:nowrap} tr.sel{background:#dbeaff} tr.off{display:none}
.plots{display:flex;gap:18px;flex-wrap:wrap}
.sw{display:inline-block;width:12px;height:12px;vertical-align:middle;margin:0 3px 0 8px;border:1px solid #666}
.zoom button{margin-right:4px} code{font-size:12px}
"""

_JS = """
(function(){
const svg=document.getElementById('strip'); if(!svg) return;
const k0=+svg.dataset.k0,k1=+svg.dataset.k1,left=+svg.dataset.left,pw=+svg.dataset.plotw;
const W=+svg.getAttribute('width'),H=+svg.getAttribute('height');
let a=k0,b=k1;
function view(){const x0=left+(a-k0)/(k1-k0)*pw,x1=left+(b-k0)/(k1-k0)*pw;
  const s=(x1-x0)/pw; svg.setAttribute('viewBox',(x0-left*s)+' 0 '+(W*s)+' '+H);
  svg.setAttribute('preserveAspectRatio','none');
  document.getElementById('zoomlabel').textContent='km '+a.toFixed(4)+' - '+b.toFixed(4);}
function zoom(f,c){c=c??(a+b)/2; let na=c-(c-a)*f, nb=c+(b-c)*f;
  if(nb-na>k1-k0){na=k0;nb=k1;} if(na<k0){nb+=k0-na;na=k0;} if(nb>k1){na-=nb-k1;nb=k1;}
  a=Math.max(k0,na); b=Math.min(k1,nb); view();}
function pan(f){const d=(b-a)*f; if(a+d<k0) {b-=a-k0;a=k0;} else if(b+d>k1){a+=k1-b;b=k1;} else {a+=d;b+=d;} view();}
document.getElementById('zin').onclick=()=>zoom(0.5); document.getElementById('zout').onclick=()=>zoom(2);
document.getElementById('zl').onclick=()=>pan(-0.3); document.getElementById('zr').onclick=()=>pan(0.3);
document.getElementById('zall').onclick=()=>{a=k0;b=k1;view();};
svg.addEventListener('wheel',e=>{e.preventDefault(); const r=svg.getBoundingClientRect();
  const c=a+((e.clientX-r.left)/r.width)*(b-a); zoom(e.deltaY<0?0.8:1.25,c);},{passive:false});
const boxes=[...document.querySelectorAll('.filters input')];
function filt(){const on=boxes.filter(x=>x.checked).map(x=>x.value);
  document.querySelectorAll('[data-index]').forEach(el=>{
    const show=on.length==0||on.some(k=>el.dataset[k]=='1'); el.classList.toggle('off',!show);});}
boxes.forEach(x=>x.onchange=filt);
function select(i){document.querySelectorAll('.sel').forEach(x=>x.classList.remove('sel'));
  document.querySelectorAll('[data-index="'+i+'"]').forEach(x=>x.classList.add('sel'));
  const row=document.querySelector('tr[data-index="'+i+'"]');
  if(row){row.scrollIntoView({block:'center'}); document.getElementById('picked').textContent=row.dataset.summary;}}
document.querySelectorAll('#strip .mark').forEach(m=>m.addEventListener('click',()=>select(m.dataset.index)));
document.querySelectorAll('tr[data-index]').forEach(r=>r.addEventListener('click',()=>select(r.dataset.index)));
view();
})();
"""


def _fmt(v: object, spec: str = "") -> str:
    if v is None:
        return ""
    return format(v, spec) if spec else str(v)


def _row_html(i: int, s: FastenerStatus, root: Path | None) -> str:
    r, e = s.row, s.row.estimate
    pos = r.fastener.position
    scan = Path(r.scan_path)
    if not scan.is_absolute() and root is not None:
        scan = root / scan
    est = "" if e is None or not e.ok else f"{e.angle_deg:.0f} &plusmn; {e.std_deg or 0:.0f}"
    if e is not None and e.ok and e.relative_angle_deg is not None:
        est += f" (relative {e.relative_angle_deg:.0f} &plusmn; {e.relative_std_deg or 0:.0f})"
    failed = "" if e is None or e.ok else f"{html.escape(str(e.failed_stage))}: {html.escape(str(e.message or ''))}"
    attrs = (
        f'data-index="{i}" data-loose="{int(s.loose)}" data-changed="{int(s.changed)}" '
        f'data-uncertain="{int(s.uncertain)}" data-failed="{int(s.failed)}" data-flagged="{int(s.flagged)}"'
    )
    summary = html.escape(
        f"{r.fastener.key} ({pos.label()}): state {s.state or '-'}, {s.action or 'no action'}; scan {scan}", quote=True
    )
    color = STATE_COLORS[s.state - 1] if s.state else "#8c8c8c"
    return (
        f'<tr {attrs} data-summary="{summary}"><td>{html.escape(s.action or "")}</td>'
        f'<td class="pos">{html.escape(pos.label())}</td><td><span class="sw" style="background:{color}"></span>'
        f"{_fmt(s.state)}</td><td>{est}</td><td>{_fmt(s.previous_state)}</td>"
        f"<td>{'' if s.change_states is None else f'{s.change_states:+d}'}</td>"
        f"<td>{html.escape(', '.join(s.alerts))}</td><td>{failed}</td>"
        f"<td>{html.escape('; '.join(e.flags) if e is not None else '')}</td>"
        f'<td><a href="{html.escape(scan.as_uri() if scan.is_absolute() else str(scan), quote=True)}">'
        f"<code>{html.escape(scan.name)}</code></a> (#{r.scan_id})</td></tr>"
    )


def render_html(
    statuses: list[FastenerStatus],
    *,
    inspection_id: str,
    inspected_at: str | None = None,
    previous: str | None = None,
    model: str | None = None,
    thresholds: Thresholds | None = None,
    title: str | None = None,
    store_root: Path | None = None,
) -> str:
    """The report page (self-contained HTML: inline CSS, SVG and a little script)."""
    th = thresholds or Thresholds()
    c = counts_of(statuses)
    todo = maintenance_list(statuses)
    esc = html.escape
    cards = "".join(f'<div class="card">{esc(k)}<b>{v}</b></div>' for k, v in c.items())
    legend = "".join(f'<span class="sw" style="background:{col}"></span>{i + 1}' for i, col in enumerate(STATE_COLORS))
    todo_idx = {id(s) for s in todo}
    rows_todo = "".join(_row_html(i, s, store_root) for i, s in enumerate(statuses) if id(s) in todo_idx)
    rows_all = "".join(_row_html(i, s, store_root) for i, s in enumerate(statuses))
    head = (
        "<tr><th>action</th><th>position</th><th>state</th><th>estimate (deg)</th><th>previous</th>"
        "<th>change</th><th>alerts</th><th>failed</th><th>flags</th><th>scan</th></tr>"
    )
    by_action = ", ".join(f"{sum(s.action == a for s in todo)} {a}" for a in ACTION_ORDER)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{esc(title or f"Inspection {inspection_id}")}</title>
<style>{_CSS}</style></head><body>
<h1>{esc(title or f"Inspection {inspection_id}")}</h1>
<div class="meta">inspected {esc(inspected_at or "(time not given)")} &middot; model {esc(model or "-")} &middot;
compared with {esc(previous or "no earlier inspection")} &middot; loose: state below {th.tight_state};
uncertain: spread over {th.uncertain_std_deg:g} deg; loosened: more than {th.loosened_states} state(s).
States are the reference-relative estimates where a fastener has a reference scan and a relative model
exists, else the absolute ones; change compares the two inspections on the same basis.</div>
<div class="cards">{cards}</div>
<h2>The line</h2>
<div class="filters">show: <label><input type="checkbox" value="loose">loose</label>
<label><input type="checkbox" value="changed">changed since last inspection</label>
<label><input type="checkbox" value="uncertain">uncertain</label>
<label><input type="checkbox" value="failed">failed</label>
<label><input type="checkbox" value="flagged">flagged</label> (none ticked: all)</div>
<div class="zoom"><button id="zin">zoom in</button><button id="zout">zoom out</button><button id="zl">&larr;</button>
<button id="zr">&rarr;</button><button id="zall">whole line</button> <span id="zoomlabel"></span>
(mouse wheel zooms at the pointer)</div>
{strip_svg(statuses)}
<div class="meta">state {legend}<span class="sw" style="background:#8c8c8c"></span>failed (crossed)
&middot; dashed outline: uncertain &middot; dot: flagged &middot; triangle: changed since the last inspection.
Click a mark: <span id="picked">(nothing selected)</span></div>
<h2>Where people look</h2><div class="plots">{km_distribution_svg(statuses)}{change_svg(statuses)}</div>
<h2>Maintenance list ({len(todo)}: {esc(by_action)})</h2>
<table id="todo">{head}{rows_todo}</table>
<h2>Every fastener ({len(statuses)})</h2>
<table id="all">{head}{rows_all}</table>
<script>{_JS}</script></body></html>
"""


__all__ = [
    "ACTION_ORDER",
    "MAINTENANCE_COLUMNS",
    "ReportFiles",
    "counts_of",
    "maintenance_list",
    "render_html",
    "write_report",
]
