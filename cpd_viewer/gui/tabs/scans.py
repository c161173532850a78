"""The scan browser (main panel, top): where am I, filters, previous / next, jump to a scan."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import viser

from cpd_viewer.gui import panels
from cpd_viewer.store import ANGLES_DEG, ScanFilter, ScanRow
from cpd_viewer.store.agreement import review_queue

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session

FILTERS: dict[str, str] = {
    "All scans": "all",
    "Unlabelled": "unlabelled",
    "Labelled": "labelled",
    "Next most useful (queue)": "queue",
    "Most uncertain first": "uncertain",
    "Model and label disagree": "disagree",
    "A stage failed": "stage_failed",
    "Flagged (unsure / bad)": "flagged",
    "Disagreements (review)": "review",
}
SUGGESTED_STATE_FILTERS = frozenset({"unlabelled", "queue", "uncertain"})
"""Filters whose State choice is the model's suggested state (their scans are mostly unlabelled)."""
STATE_OPTIONS = ("any state", *(f"{a}°" for a in ANGLES_DEG))
MAX_OPTIONS = 400
"""Scans listed in the scan dropdown (a window around the current one)."""


class ScanBrowser:
    """Counts, filters, the scan dropdown, previous / next / most useful, jump.

    State: the ids of the current filter in order (``filter_ids``) and the dropdown's
    title -> id map (``option_ids``).
    """

    def __init__(self, session: Session) -> None:
        self.s = session
        self.filter_ids: list[int] = []
        self.option_ids: dict[str, int] = {}
        g = session.gui
        self.info_md = g.add_markdown("_Loading…_")
        self.counts_md = g.add_markdown("")
        with g.add_folder("Scans"):
            self.filter_dd = g.add_dropdown("Filter", tuple(FILTERS), initial_value="All scans")
            self.state_dd = g.add_dropdown("State", STATE_OPTIONS, initial_value="any state")
            self.scan_dd = g.add_dropdown("Scan", ("(none)",), initial_value="(none)")
            self.nav = g.add_button_group("Go", ("◀ Previous", "Next ▶", "Most useful"))
            self.jump_text = g.add_text("Jump to (id or name)", "")
            self.jump_btn = g.add_button("Jump", icon=viser.Icon.SEARCH, color="gray")
        u = session.user
        self.filter_dd.on_update(lambda e: u(self.refresh))
        self.state_dd.on_update(lambda e: u(self.refresh))
        self.scan_dd.on_update(lambda e: u(self._scan_chosen))
        self.nav.on_click(lambda e: self._nav(self.nav.value))
        self.jump_btn.on_click(lambda e: self.jump(self.jump_text.value))

    @property
    def filter_key(self) -> str:
        """The preset name of the chosen filter (``"all"``, ``"unlabelled"``, ``"queue"``, ...)."""
        return FILTERS.get(self.filter_dd.value, "all")

    def _filter(self) -> ScanFilter:
        name = self.filter_key
        kw: dict[str, Any] = {}
        if name == "stage_failed":
            kw["config_hash"] = self.s.ws.config_hash
        st = self.state_dd.value
        if st != "any state":
            # Unlabelled scans have no label state: there the state is the model's suggestion.
            kw["predicted_state_deg" if self.state_is_suggested else "state_deg"] = int(st.rstrip("°"))
        return ScanFilter.preset(name, **kw)

    @property
    def state_is_suggested(self) -> bool:
        """Whether the State filter reads the model's suggestion (filters of unlabelled scans) rather
        than the label."""
        return self.filter_key in SUGGESTED_STATE_FILTERS

    @property
    def filter_title(self) -> str:
        """The filter as the counts line says it: ``Unlabelled · model suggests 90°``."""
        st = self.state_dd.value
        if st == "any state" or self.filter_key == "review":
            return self.filter_dd.value
        return f"{self.filter_dd.value} · {'model suggests' if self.state_is_suggested else 'labelled'} {st}"

    def refresh(self) -> None:
        """Re-query the filtered list, the dropdown and the counts (after any write, any browser)."""
        s = self.s
        with s.lock:
            if self.filter_key == "review":  # annotators disagree, or a label contradicts a golden scan
                rows = [r for r in (s.row_of(i) for i in review_queue(s.ws.store)) if r is not None]
            else:
                rows = s.ws.store.list_scans(self._filter())
            self.filter_ids = [r.scan.id for r in rows]
            pos = self.filter_ids.index(s.scan_id) if s.scan_id in self.filter_ids else 0
            lo = max(0, min(pos - MAX_OPTIONS // 2, len(rows) - MAX_OPTIONS))
            window = rows[lo : lo + MAX_OPTIONS]
            titles = [panels.scan_title(r) for r in window]
            self.option_ids = dict(zip(titles, (r.scan.id for r in window), strict=True))
            current = next((t for t, i in self.option_ids.items() if i == s.scan_id), None)
            with s.quiet():
                if titles:
                    self.scan_dd.options = tuple(titles) if current else ("(not in this filter)", *titles)
                    self.scan_dd.value = current or "(not in this filter)"  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
                else:
                    self.scan_dd.options = ("(no scans)",)
                    self.scan_dd.value = "(no scans)"  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.refresh_counts()
            if s.scan_id is not None:
                s.row = next((r for r in rows if r.scan.id == s.scan_id), None) or s.row_of(s.scan_id)
                s.refresh_scan_panels()

    def refresh_counts(self) -> None:
        """The counts line: labelled / unlabelled / per state, and the position in the filter."""
        s = self.s
        c = s.ws.store.counts(config_hash=s.ws.config_hash)
        n = len(self.filter_ids)
        i = self.filter_ids.index(s.scan_id) + 1 if s.scan_id in self.filter_ids else 0
        hint = ""
        if not n and self.state_is_suggested and self.state_dd.value != "any state" and s.ws.active_model() is None:
            hint = "no model yet: the State filter on unlabelled scans uses the model's suggestion"
        self.counts_md.content = panels.counts_markdown(c, position=(i, n), filter_name=self.filter_title, hint=hint)

    def show_info(self, row: ScanRow | None, n_points: int | None, units: str | None) -> None:
        """The scan header (id, file, fastener, label, flags)."""
        info = panels.scan_info_markdown(row, n_points, units)
        if self.s.context.template_changed:
            info = (
                "⚠ **The fastener template changed since this workspace was made**: cached features and "
                "models may be stale (re-extract, retrain).\n\n"
            ) + info
        self.info_md.content = info

    def _scan_chosen(self) -> None:
        sid = self.option_ids.get(self.scan_dd.value)
        if sid is not None and sid != self.s.scan_id:
            self.s.go_to(sid)

    def _nav(self, which: str) -> None:
        if which.startswith("◀"):
            self.previous()
        elif which.startswith("Next"):
            self.next()
        else:
            self.next_useful()

    def neighbour(
        self, step: int, of: int | None = None, *, wrap: bool = False, exclude: set[int] | frozenset[int] = frozenset()
    ) -> int | None:
        """The scan ``step`` places from ``of`` (default: the current scan) in the filter, or None.

        Args:
            step: +1 next, -1 previous.
            of: The scan to count from (it may have left the filter: then the nearest by id).
            wrap: Past the end, start again at the other end.
            exclude: Scans never returned.
        """
        ids = [i for i in self.filter_ids if i not in exclude or i == of]
        cur = self.s.scan_id if of is None else of
        if not ids:
            return None
        if cur in ids:
            j = ids.index(cur) + step
            if 0 <= j < len(ids):
                return ids[j] if ids[j] not in exclude else None
            nxt = ids[j % len(ids)] if wrap else None
            return None if nxt is None or nxt == cur or nxt in exclude else nxt
        # Current scan left the filter (e.g. just labelled in 'Unlabelled'): the nearest by id.
        after = [i for i in ids if (i > (cur or -1)) == (step > 0) and i not in exclude]
        if not after:
            rest = [i for i in ids if i not in exclude and i != cur]
            if not wrap or not rest:
                return None
            return min(rest) if step > 0 else max(rest)
        return min(after) if step > 0 else max(after)

    def next(self) -> None:
        """Go to the next scan of the filter that no other annotator has open, wrapping to its
        start (a notice when it wraps)."""
        busy = self.s.held_by_others()
        sid = self.neighbour(+1, exclude=busy)
        if sid is None:
            sid = self.neighbour(+1, wrap=True, exclude=busy)
            if sid is None:
                self.s.notify("End of list", f"No other scan in '{self.filter_title}'.", auto_close=3)
                return
            self.s.notify("From the start", f"Back to the first scan of '{self.filter_title}'.", auto_close=2)
        self.s.go_to(sid)

    def previous(self) -> None:
        """Go to the previous scan of the filter that no other annotator has open, wrapping to its
        end (a notice when it wraps)."""
        busy = self.s.held_by_others()
        sid = self.neighbour(-1, exclude=busy)
        if sid is None:
            sid = self.neighbour(-1, wrap=True, exclude=busy)
            if sid is None:
                self.s.notify("Start of list", f"No other scan in '{self.filter_title}'.", auto_close=3)
                return
            self.s.notify("From the end", f"On to the last scan of '{self.filter_title}'.", auto_close=2)
        self.s.go_to(sid)

    def next_useful(self) -> None:
        """Go to the most useful scan to label next (the workspace's queue)."""
        s = self.s
        sid = s.ws.next_useful(exclude=s.held_by_others() | ({s.scan_id} if s.scan_id is not None else set()))
        if sid is None:
            s.notify("Queue empty", "Every scan is labelled (or flagged bad).", color="green", auto_close=4)
            return
        s.go_to(sid)

    def jump(self, text: str) -> None:
        """Go to a scan by id (``12``, ``#12``) or by part of its file name."""
        s = self.s
        t = (text or "").strip().lstrip("#")
        if not t:
            return
        sid = None
        if t.isdigit() and s.ws.store.get_scan(int(t)) is not None:
            sid = int(t)
        else:
            rows = s.ws.store.list_scans(ScanFilter(path_contains=t), limit=1)
            sid = rows[0].scan.id if rows else None
        if sid is None:
            s.notify("Not found", f"No scan with id or name '{t}'.", color="yellow", auto_close=4)
            return
        s.go_to(sid)


__all__ = ["FILTERS", "MAX_OPTIONS", "STATE_OPTIONS", "SUGGESTED_STATE_FILTERS", "ScanBrowser"]
