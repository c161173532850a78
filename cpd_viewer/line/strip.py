"""The track manager's pictures as SVG: the line as a strip, state per km, change between inspections.

Pure functions from ``FastenerStatus`` lists to SVG text (no I/O): the static report embeds
them; the app's Line tab draws the same marks from the same data (``strip_marks``).

The strip: x is the kilometre point, one lane per (side, position) of the rail seat (left
field, left gauge, right gauge, right field), one mark per fastener coloured by its estimated
state (red: loose ... green: fully tight), grey with a cross when the scan failed, a dashed
outline when uncertain, a dot when flagged, a black triangle above when the state changed since
the last inspection. Marks carry ``data-*`` attributes for the page's filters and a tooltip.
"""

from __future__ import annotations

import html
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from .status import FastenerStatus

STATE_COLORS: tuple[str, ...] = ("#d73027", "#f46d43", "#fdae61", "#fee08b", "#d9ef8b", "#66bd63", "#1a9850")
"""Fill of states 1..7 (RdYlGn: 1 = fully loose is red, 7 = fully tight is green)."""
FAILED_COLOR = "#8c8c8c"
PENDING_COLOR = "#e0e0e0"
LANES: tuple[tuple[str, str], ...] = (("left", "field"), ("left", "gauge"), ("right", "gauge"), ("right", "field"))


def state_color(state: int | None, failed: bool = False) -> str:
    """The fill of a mark."""
    if failed:
        return FAILED_COLOR
    if state is None:
        return PENDING_COLOR
    return STATE_COLORS[max(1, min(7, int(state))) - 1]


@dataclass(frozen=True)
class Mark:
    """One fastener on the strip (what the SVG and the app's Line tab draw)."""

    index: int
    """Position in the status list."""
    km: float
    lane: int
    """Row of the strip (``LANES`` order; other sides/positions after them)."""
    color: str
    state: int | None
    loose: bool
    changed: bool
    uncertain: bool
    failed: bool
    flagged: bool
    title: str
    """Tooltip: position, estimate, change, alerts, scan."""
    scan_id: int


def _lane_names(statuses: Sequence[FastenerStatus]) -> list[str]:
    names = [f"{s} {p}" for s, p in LANES]
    for st in statuses:
        pos = st.row.fastener.position
        n = f"{pos.side or '?'} {pos.position or '?'}"
        if n not in names:
            names.append(n)
    return names


def strip_marks(statuses: Sequence[FastenerStatus]) -> tuple[list[Mark], list[str]]:
    """Marks of every fastener and the lane names. Fasteners without a kilometre point are
    placed after the last known one, in list order (0.6 m apart)."""
    lanes = _lane_names(statuses)
    kms = [s.row.fastener.position.km for s in statuses if s.row.fastener.position.km is not None]
    next_km = (max(kms) if kms else 0.0) + 0.0006
    marks = []
    for i, st in enumerate(statuses):
        pos = st.row.fastener.position
        km = pos.km
        if km is None:
            km, next_km = next_km, next_km + 0.0006
        lane = lanes.index(f"{pos.side or '?'} {pos.position or '?'}")
        e = st.row.estimate
        est = (
            "no estimate yet"
            if e is None
            else (
                f"{e.angle_deg:.0f} deg +- {e.std_deg or 0:.0f} (state {st.state})"
                if e.ok
                else f"failed at {e.failed_stage}: {e.message}"
            )
        )
        if e is not None and e.ok and e.relative_angle_deg is not None:
            est += f"; relative to its reference {e.relative_angle_deg:.0f} deg +- {e.relative_std_deg or 0:.0f}"
        change = (
            "" if st.change_states is None else f"; change {st.change_states:+d} states since {st.previous_inspection}"
        )
        alerts = f"; {', '.join(st.alerts)}" if st.alerts else ""
        title = f"{st.row.fastener.key} ({pos.label()}): {est}{change}{alerts}; scan {st.row.scan_path}"
        marks.append(
            Mark(
                i,
                float(km),
                lane,
                state_color(st.state, st.failed),
                st.state,
                st.loose,
                st.changed,
                st.uncertain,
                st.failed,
                st.flagged,
                title,
                st.row.scan_id,
            )
        )
    return marks, lanes


def _nice_step(span: float, n: int = 8) -> float:
    if span <= 0:
        return 0.001
    raw = span / n
    mag = 10 ** math.floor(math.log10(raw))
    return next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)


def strip_svg(
    statuses: Sequence[FastenerStatus],
    *,
    width: int = 1100,
    lane_h: int = 22,
    km_window: tuple[float, float] | None = None,
    click_js: str | None = None,
    left: int = 110,
    show: Callable[[Mark], bool] | None = None,
    titles: bool = True,
) -> str:
    """The line strip (module docstring) as an ``<svg>`` element; ``id="strip"``, marks
    ``class="mark"`` with ``data-loose/changed/uncertain/failed/index`` attributes.

    Args:
        km_window: Draw only this stretch (km, km): the zoom of the app's Line tab.
        click_js: ``onclick`` script of the whole strip (one handler for every mark: it reads
            ``event.target.closest('.mark').dataset.scan``); the app's Line tab opens the scan.
        left: Width of the lane names (px).
        show: Draw only the marks it accepts (the app's filters).
        titles: A tooltip per mark (leave out for very many marks: the page stays small).
    """
    marks, lanes = strip_marks(statuses)
    top, bottom = 18, 34
    h = top + lane_h * len(lanes) + bottom
    if not marks:
        return f'<svg id="strip" width="{width}" height="{h}"><text x="10" y="20">no fasteners</text></svg>'
    k0, k1 = min(m.km for m in marks), max(m.km for m in marks)
    pad = max((k1 - k0) * 0.02, 0.0003)
    k0, k1 = k0 - pad, k1 + pad
    if km_window is not None and km_window[1] > km_window[0]:
        k0, k1 = float(km_window[0]), float(km_window[1])
    marks = [m for m in marks if k0 <= m.km <= k1 and (show is None or show(m))]
    plot_w = width - left - 10

    def x(km: float) -> float:
        return left + (km - k0) / (k1 - k0) * plot_w

    per_lane = max(len(marks) / max(len(lanes), 1), 1)
    w = max(2.0, min(12.0, plot_w / per_lane * 0.7))
    click = "" if click_js is None else f' onclick="{html.escape(click_js, quote=True)}" style="cursor:pointer"'
    out = [
        (
            f'<svg id="strip" xmlns="http://www.w3.org/2000/svg" width="{width}" height="{h}" '
            f'data-k0="{k0:.6f}" data-k1="{k1:.6f}" data-left="{left}" data-plotw="{plot_w}"{click}>'
        )
    ]
    for j, name in enumerate(lanes):
        y = top + j * lane_h
        out.append(
            f'<rect x="{left}" y="{y}" width="{plot_w}" height="{lane_h - 2}" fill="#f7f7f7"/>'
            f'<text x="{left - 6}" y="{y + lane_h * 0.65:.1f}" text-anchor="end" font-size="12">'
            f"{html.escape(name)}</text>"
        )
    step = _nice_step(k1 - k0, max(2, int(plot_w // 90)))  # a label every ~90 px at least
    t = math.ceil(k0 / step) * step
    axis_y = top + lane_h * len(lanes) + 4
    out.append(f'<g class="axis"><text x="{left - 6}" y="{axis_y + 14}" text-anchor="end" font-size="11">km</text>')
    while t <= k1:
        out.append(
            f'<line x1="{x(t):.1f}" x2="{x(t):.1f}" y1="{top}" y2="{axis_y}" stroke="#ccc"/>'
            f'<text x="{x(t):.1f}" y="{axis_y + 14}" text-anchor="middle" font-size="11">{t:.4f}</text>'
        )
        t += step
    out.append('</g><g class="marks">')
    for m in marks:
        y = top + m.lane * lane_h + 2
        mh = lane_h - 6
        cx = x(m.km)
        dash = (
            ' stroke-dasharray="2,1.5" stroke="#000" stroke-width="1.2"'
            if m.uncertain
            else ' stroke="#333" stroke-width="0.4"'
        )
        attrs = (
            f'class="mark" data-index="{m.index}" data-scan="{m.scan_id}" data-km="{m.km:.6f}" '
            f'data-loose="{int(m.loose)}" data-changed="{int(m.changed)}" data-uncertain="{int(m.uncertain)}" '
            f'data-failed="{int(m.failed)}" data-flagged="{int(m.flagged)}"'
        )
        tip = f"<title>{html.escape(m.title)}</title>" if titles else ""
        g = [
            f"<g {attrs}>{tip}",
            f'<rect x="{cx - w / 2:.2f}" y="{y}" width="{w:.2f}" height="{mh}" fill="{m.color}"{dash}/>',
        ]
        if m.failed:
            g.append(
                f'<path d="M{cx - w / 2:.2f},{y} l{w:.2f},{mh} M{cx + w / 2:.2f},{y} l{-w:.2f},{mh}" '
                'stroke="#000" stroke-width="1"/>'
            )
        if m.flagged:
            g.append(f'<circle cx="{cx:.2f}" cy="{y + mh / 2}" r="{max(1.2, w / 5):.2f}" fill="#000"/>')
        if m.changed:
            g.append(f'<path d="M{cx - 3:.2f},{y - 1} l3,-4 l3,4 z" fill="#000"/>')
        out.append("".join(g) + "</g>")
    out.append("</g></svg>")
    return "".join(out)


def km_distribution_svg(statuses: Sequence[FastenerStatus], *, width: int = 540, height: int = 220) -> str:
    """Stacked bars: how many fasteners of each state (and failed) per kilometre bin."""
    marks, _ = strip_marks(statuses)
    if not marks:
        return "<svg></svg>"
    k0, k1 = min(m.km for m in marks), max(m.km for m in marks)
    step = _nice_step(k1 - k0, 10) if k1 > k0 else 0.001
    b0 = math.floor(k0 / step)
    nb = math.floor(k1 / step) - b0 + 1
    counts = [[0] * 8 for _ in range(nb)]  # states 1..7, then failed/pending
    for m in marks:
        b = min(nb - 1, math.floor(m.km / step) - b0)
        counts[b][7 if m.state is None else m.state - 1] += 1
    left, bottom, top = 36, 40, 10
    pw, ph = width - left - 10, height - top - bottom
    cmax = max(1, max(sum(c) for c in counts))
    bw = pw / nb
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="plot">']
    for b, c in enumerate(counts):
        y = float(top + ph)
        for s in range(8):
            if not c[s]:
                continue
            hh = c[s] / cmax * ph
            y -= hh
            color = FAILED_COLOR if s == 7 else STATE_COLORS[s]
            name = "failed / none" if s == 7 else f"state {s + 1}"
            out.append(
                f'<rect x="{left + b * bw + 1:.1f}" y="{y:.1f}" width="{max(bw - 2, 1):.1f}" height="{hh:.1f}" '
                f'fill="{color}"><title>km {(b0 + b) * step:.4f}: {c[s]} x {name}</title></rect>'
            )
        if nb <= 12 or b % max(1, nb // 6) == 0:
            out.append(
                f'<text x="{left + (b + 0.5) * bw:.1f}" y="{top + ph + 14}" font-size="10" '
                f'text-anchor="middle">{(b0 + b) * step:.4f}</text>'
            )
    out.append(
        f'<text x="{left}" y="{height - 6}" font-size="11">fasteners per state, by km (bins of {step * 1000:g} m)'
        f'</text><text x="4" y="{top + 10}" font-size="10">{cmax}</text>'
        f'<line x1="{left}" x2="{left}" y1="{top}" y2="{top + ph}" stroke="#999"/></svg>'
    )
    return "".join(out)


def change_svg(statuses: Sequence[FastenerStatus], *, width: int = 540, height: int = 220) -> str:
    """Histogram of the state change since the previous inspection (-6 ... +6 states)."""
    changes = [s.change_states for s in statuses if s.change_states is not None]
    if not changes:
        return (
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="60" class="plot"><text x="8" y="30" '
            'font-size="12">no previous inspection of these fasteners: no change to show</text></svg>'
        )
    bins = list(range(-6, 7))
    counts = [changes.count(b) for b in bins]
    left, bottom, top = 36, 40, 10
    pw, ph = width - left - 10, height - top - bottom
    cmax = max(counts)
    bw = pw / len(bins)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="plot">']
    for j, (b, c) in enumerate(zip(bins, counts, strict=True)):
        hh = c / cmax * ph if cmax else 0
        color = "#d73027" if b < -1 else "#fdae61" if b == -1 else "#1a9850" if b == 0 else "#4575b4"
        out.append(
            f'<rect x="{left + j * bw + 1:.1f}" y="{top + ph - hh:.1f}" width="{bw - 2:.1f}" height="{hh:.1f}" '
            f'fill="{color}"><title>{b:+d} states: {c} fasteners</title></rect>'
            f'<text x="{left + (j + 0.5) * bw:.1f}" y="{top + ph + 14}" font-size="10" text-anchor="middle">'
            f"{b:+d}</text>"
        )
        if c:
            out.append(
                f'<text x="{left + (j + 0.5) * bw:.1f}" y="{top + ph - hh - 2:.1f}" font-size="10" '
                f'text-anchor="middle">{c}</text>'
            )
    out.append(
        f'<text x="{left}" y="{height - 6}" font-size="11">change of the estimated state since the previous '
        "inspection (negative: looser)</text></svg>"
    )
    return "".join(out)


__all__ = [
    "FAILED_COLOR",
    "LANES",
    "PENDING_COLOR",
    "STATE_COLORS",
    "Mark",
    "change_svg",
    "km_distribution_svg",
    "state_color",
    "strip_marks",
    "strip_svg",
]
