"""The Line tab: the track manager's view of an inspection (issue 10).

The line as a strip (``line.strip``: one mark per fastener, coloured by its estimated state;
failed crossed, uncertain dashed, flagged dotted, changed since the last inspection marked),
filters (loose, changed, uncertain, failed, flagged), zoom along the kilometres, the state per
km and the change between inspections, and the maintenance counts. Clicking a mark opens its
scan in this browser with its layers (``Session.go_to``): the strip's one click handler writes
the mark's scan id into the tab's "Open scan" box, whose update the server receives like any
other input.

Data: ``line.status.fastener_statuses`` of the chosen inspection (the store's batch results;
``cpd-viewer batch`` writes them). Drawing only: the tab reads the store and sends intents.
"""

from __future__ import annotations

import json
import logging
from typing import TYPE_CHECKING

import viser

from cpd_viewer.errors import CpdError

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session
    from cpd_viewer.line.status import FastenerStatus
    from cpd_viewer.line.strip import Mark

log = logging.getLogger(__name__)

OPEN_LABEL = "Open scan"
"""Label of the text box a mark's click writes its scan id into."""
FILTERS: tuple[tuple[str, str], ...] = (
    ("loose", "Loose"),
    ("changed", "Changed since last inspection"),
    ("uncertain", "Uncertain"),
    ("failed", "Failed"),
    ("flagged", "Flagged"),
)
STRIP_WIDTH = 380


OPEN_SCAN_JS = (
    "var m=event.target.closest('.mark');if(!m)return;"
    "var l=[].slice.call(document.querySelectorAll('label')).find(function(x){"
    f"return x.textContent.trim()=={json.dumps(OPEN_LABEL)};}});if(!l)return;"
    "var r=l.closest('.mantine-Flex-root');var i=r&&r.querySelector('input');if(!i)return;"
    "var s=Object.getOwnPropertyDescriptor(HTMLInputElement.prototype,'value').set;"
    "s.call(i,m.dataset.scan+'#'+Date.now());i.dispatchEvent(new Event('input',{bubbles:true}));"
)
"""The strip's one click handler: the clicked mark's scan id (and the time, so a second click on
the same mark is a new value) goes into the "Open scan" box, whose input event the server gets."""
MAX_TITLES = 1500
"""Above this many marks in the window the strip has no per-mark tooltips (the page stays small)."""


class LineTab:
    """The Line tab of one session (see the module docstring)."""

    def __init__(self, session: Session) -> None:
        self.s = session
        self.statuses: list[FastenerStatus] = []
        self.km_range: tuple[float, float] = (0.0, 0.0)
        self.opened: list[int] = []
        """Scan ids opened from the strip (tests read it)."""
        g = session.gui
        u = session.user
        self.summary_md = g.add_markdown("")
        self.inspection_dd = g.add_dropdown("Inspection", ("(none)",), initial_value="(none)")
        self.inspection_dd.on_update(lambda e: u(self.refresh))
        self.filter_cbs = {}
        with g.add_folder("Show only", expand_by_default=True):
            for key, label in FILTERS:
                cb = g.add_checkbox(label, False)
                cb.on_update(lambda e: u(self.redraw))
                self.filter_cbs[key] = cb
        self.zoom = g.add_multi_slider("km", min=0.0, max=1.0, step=0.0001, initial_value=(0.0, 1.0))
        self.zoom.on_update(lambda e: u(self.redraw))
        self.whole_btn = g.add_button("Whole line", icon=viser.Icon.ZOOM_RESET)
        self.whole_btn.on_click(lambda e: self.reset_zoom())
        self.strip_html = g.add_html("")
        self.open_txt = g.add_text(OPEN_LABEL, "", hint="a mark's click puts its scan id here; or type an id")
        self.open_txt.on_update(lambda e: u(self.open_from_text))
        self.plots_html = g.add_html("")
        self.refresh_btn = g.add_button("Refresh from the store", icon=viser.Icon.REFRESH)
        self.refresh_btn.on_click(lambda e: self.refresh_inspections())
        self.refresh_inspections()

    # -- data ----------------------------------------------------------------------------------
    def refresh_inspections(self) -> None:
        """Re-read the inspections (after a batch) and show the latest, or the chosen one."""
        ins = [i.id for i in self.s.ws.store.list_inspections()]
        options = tuple(ins) or ("(none)",)
        cur = self.inspection_dd.value
        with self.s.quiet():
            self.inspection_dd.options = options
            self.inspection_dd.value = cur if cur in ins else options[-1]  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
        self.refresh()

    def refresh(self) -> None:
        """Statuses of the chosen inspection, then the strip."""
        from cpd_viewer.line.status import fastener_statuses

        iid = self.inspection_dd.value
        self.statuses = []
        if iid != "(none)":
            try:
                self.statuses = fastener_statuses(self.s.ws.store, iid)
            except CpdError as err:
                self.s.notify("Line", str(err), color="red")
        kms = [st.row.fastener.position.km for st in self.statuses if st.row.fastener.position.km is not None]
        lo, hi = (min(kms), max(kms)) if kms else (0.0, 1.0)
        if hi - lo < 0.001:
            lo, hi = lo - 0.0005, hi + 0.0005
        self.km_range = (lo, hi)
        with self.s.quiet():
            self.zoom.min, self.zoom.max = lo, hi
            self.zoom.step = max((hi - lo) / 1000.0, 1e-6)
            self.zoom.value = (lo, hi)  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
        self.redraw()

    def reset_zoom(self) -> None:
        """Show the whole line."""
        with self.s.quiet():
            self.zoom.value = self.km_range  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
        self.redraw()

    # -- drawing -------------------------------------------------------------------------------
    def wanted(self, mark: Mark) -> bool:
        """The filters: none ticked shows all; else a mark must have one of the ticked properties."""
        on = [k for k, cb in self.filter_cbs.items() if cb.value]
        return not on or any(getattr(mark, k) for k in on)

    def redraw(self) -> None:
        """The strip, the plots and the counts for the filters and the zoom."""
        from cpd_viewer.line.report import counts_of, maintenance_list
        from cpd_viewer.line.strip import change_svg, km_distribution_svg, strip_svg

        sts = self.statuses
        if not sts:
            self.summary_md.content = (
                "**No inspection yet.** Run `cpd-viewer batch WORKSPACE SCANS...` with a line manifest, then *Refresh*."
            )
            self.strip_html.content = ""
            self.plots_html.content = ""
            return
        c = counts_of(sts)
        todo = maintenance_list(sts)
        self.summary_md.content = (
            f"**{self.inspection_dd.value}**: {c['fasteners']} fasteners: {c['tight']} tight, **{c['loose']} loose**, "
            f"{c['failed']} failed, {c['uncertain']} uncertain, {c['changed']} changed ({c['loosened']} loosened, "
            f"{c['turned-back']} turned back). **{len(todo)} to act on** (`cpd-viewer report` writes the list)."
        )
        w0, w1 = (float(v) for v in self.zoom.value)
        n_win = sum(1 for st in sts if st.row.fastener.position.km is None or w0 <= st.row.fastener.position.km <= w1)
        self.strip_html.content = strip_svg(
            sts,
            width=STRIP_WIDTH,
            lane_h=20,
            left=78,
            km_window=(w0, w1),
            click_js=OPEN_SCAN_JS,
            show=self.wanted,
            titles=n_win <= MAX_TITLES,
        )
        self.plots_html.content = km_distribution_svg(sts, width=STRIP_WIDTH, height=170) + change_svg(
            sts, width=STRIP_WIDTH, height=170
        )

    # -- intents -------------------------------------------------------------------------------
    def open_from_text(self) -> None:
        """Open the scan whose id the box holds (``<id>`` or ``<id>#<click time>``)."""
        text = str(self.open_txt.value).split("#", 1)[0].strip()
        if not text:
            return
        try:
            scan_id = int(text)
        except ValueError:
            self.s.notify("Open scan", f"not a scan id: {text!r}", color="red")
            return
        if self.s.ws.store.get_scan(scan_id) is None:
            self.s.notify("Open scan", f"no scan with id {scan_id}", color="red")
            return
        self.open_scan(scan_id)

    def open_scan(self, scan_id: int) -> None:
        """Show the scan (with its layers) in this browser."""
        self.opened.append(scan_id)
        self.s.go_to(scan_id)


__all__ = ["FILTERS", "MAX_TITLES", "OPEN_LABEL", "OPEN_SCAN_JS", "LineTab"]
