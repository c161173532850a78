"""Labelling (main panel): the model's suggestion, angle buttons and hotkeys, direction, unsure,
bad-scan flags, notes, auto-advance, blind mode, undo, the annotator and the scan's history."""

from __future__ import annotations

import contextlib
import logging
from typing import TYPE_CHECKING, Any

import viser

from cpd_viewer.errors import CpdError
from cpd_viewer.gui import panels
from cpd_viewer.gui.events import EventKind
from cpd_viewer.store import ANGLES_DEG

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session

log = logging.getLogger(__name__)

HOTKEYS = (
    "Hotkeys (click the 3D view first): **0-6** label 0°…270° · **N** next · **B** previous · "
    "**M** next most useful · **Z** undo · **U** toggle unsure · **T** toggle tighten/loosen · Ctrl+K palette"
)
ANNOTATOR_KEY = "cpd_viewer.annotator"
"""Browser localStorage key of the annotator name this browser used last."""


class LabelPanel:
    """The Label and History folders and the labelling hotkeys.

    State: this browser's undo stack (its own labels and flags, newest last), the model's
    suggestion for the shown scan and whether it was revealed (blind mode).
    """

    def __init__(self, session: Session, annotator: str | None, *, annotator_fixed: bool = False) -> None:
        self.s = session
        self.undo_stack: list[tuple[str, int, int | str]] = []
        self.suggestion: Any = None  # workspace.Suggestion | None
        self.revealed = False
        g = session.gui
        with g.add_folder("Label", expand_by_default=True):
            self.suggest_md = g.add_markdown("")
            self.angle_group = g.add_button_group("Angle (°)", tuple(str(a) for a in ANGLES_DEG))
            self.direction_dd = g.add_dropdown("Direction", ("tighten", "loosen"), initial_value="tighten")
            self.note_text = g.add_text("Note", "")
            self.unsure_cb = g.add_checkbox("Unsure", False, hint="Flag this scan as unsure when you label it")
            self.auto_cb = g.add_checkbox("Auto-advance", True, hint="Go to the next scan after labelling")
            self.blind_cb = g.add_checkbox("Blind mode", False, hint="Hide the model's suggestion until the label is in")
            self.undo_btn = g.add_button("Undo last action", icon=viser.Icon.ARROW_BACK_UP)
            with g.add_folder("Flag", expand_by_default=False):
                self.bad_reason = g.add_text("Bad scan reason", "")
                self.bad_btn = g.add_button("Flag bad scan", color="red", icon=viser.Icon.FLAG)
                self.clear_btn = g.add_button("Clear flags", icon=viser.Icon.FLAG_OFF)
            self.annotator_text = g.add_text("Annotator", annotator or "", disabled=annotator_fixed,
                                             hint="Your name: stored with every label and flag")
        with g.add_folder("History", expand_by_default=True):
            self.history_md = g.add_markdown("")
        g.add_markdown(HOTKEYS)
        u = session.user
        self.angle_group.on_click(lambda e: self.label(int(self.angle_group.value)))
        self.undo_btn.on_click(lambda e: self.undo())
        self.bad_btn.on_click(lambda e: self.flag_bad(self.bad_reason.value))
        self.clear_btn.on_click(lambda e: self.clear_flags())
        self.blind_cb.on_update(lambda e: u(self.refresh_suggestion))
        self.annotator_text.on_update(lambda e: u(self._remember_annotator))
        self.commands = self._build_commands()

    def _build_commands(self) -> list[Any]:
        g, s = self.s.gui, self.s
        commands = []
        for i, a in enumerate(ANGLES_DEG):
            c = g.add_command(f"Label {a}°", hotkey=str(i), description=f"state {i + 1}")  # type: ignore[arg-type]
            c.on_trigger(lambda e, a=a: self.label(a))
            commands.append(c)
        for label, key, fn in (
            ("Next scan", "N", lambda e: s.browser.next()),
            ("Previous scan", "B", lambda e: s.browser.previous()),
            ("Next most useful scan", "M", lambda e: s.browser.next_useful()),
            ("Undo last action", "Z", lambda e: self.undo()),
            ("Toggle unsure", "U", lambda e: self._toggle(self.unsure_cb)),
            ("Toggle tighten / loosen", "T", lambda e: self._toggle_direction()),
        ):
            c = g.add_command(label, hotkey=key)  # type: ignore[arg-type]
            c.on_trigger(fn)
            commands.append(c)
        return commands

    # -- small helpers ---------------------------------------------------------------------
    @staticmethod
    def _toggle(cb: Any) -> None:
        cb.value = not cb.value

    def _toggle_direction(self) -> None:
        self.direction_dd.value = "loosen" if self.direction_dd.value == "tighten" else "tighten"

    def _remember_annotator(self) -> None:
        if self.s.client is not None and self.annotator:
            with contextlib.suppress(Exception):
                self.s.client.local_storage.set_item(ANNOTATOR_KEY, self.annotator)

    @property
    def annotator(self) -> str:
        """The name labels are stored under ('' until the annotator gives one)."""
        return (self.annotator_text.value or "").strip()

    def scan_changed(self) -> None:
        """A different scan is shown: its suggestion is hidden again in blind mode."""
        self.revealed = False

    def show_history(self, scan_id: int) -> None:
        """The scan's label and flag events, newest first."""
        st = self.s.ws.store
        self.history_md.content = panels.history_markdown(st.label_history(scan_id), st.flag_history(scan_id))

    def refresh_suggestion(self) -> None:
        """The active model's estimate for the shown scan (hidden in blind mode until labelled)."""
        s = self.s
        sid = s.scan_id
        rec = s.ws.active_model()
        if sid is None:
            self.suggestion = None
            self.suggest_md.content = panels.suggestion_markdown(None, None, None, hidden=False)
            return
        feats = None  # None: the cached vector of the model's feature set
        r = s.result
        if (s.ws.model_features == "cpd" and r is not None and r.ok and s.loaded_id == sid
                and r.config_hash == s.ws.config_hash):
            feats = r.feature_vector
        try:
            self.suggestion = s.ws.suggestion(sid, feats)
        except (CpdError, ValueError) as err:
            log.warning("suggestion failed: %s", err)
            self.suggestion = None
        sg = self.suggestion
        hidden = bool(self.blind_cb.value) and not self.revealed
        self.suggest_md.content = panels.suggestion_markdown(
            None if sg is None else sg.angle_deg, None if sg is None else sg.std_deg,
            None if rec is None else rec.version, hidden=hidden,
            reason="features not computed yet" if sg is None and rec is not None else "",
        )

    # -- intents ---------------------------------------------------------------------------
    def _who(self) -> str | None:
        name = self.annotator
        if not name:
            self.s.notify("Who is labelling?", "Type your name in 'Annotator' (Label panel) first: every label "
                          "and flag is stored with it.", color="yellow", auto_close=6)
            return None
        return name

    def label(self, angle_deg: int) -> int | None:
        """Record a label for the current scan (button, hotkey); returns the event id."""
        s = self.s
        with s.lock:
            sid = s.scan_id
            if sid is None:
                s.notify("No scan", "Select a scan first.", color="yellow", auto_close=3)
                return None
            who = self._who()
            if who is None:
                return None
            nxt = self._next_after_label(sid)
            sg = self.suggestion
            blind = bool(self.blind_cb.value) and not self.revealed and sg is not None
            note = (self.note_text.value or "").strip() or None
            try:
                ev = s.ws.store.add_label(
                    sid, int(angle_deg), self.direction_dd.value, who, s.cfg_hash,
                    model_version=None if sg is None else sg.model_version,
                    suggestion_deg=None if sg is None else sg.angle_deg,
                    suggestion_std_deg=None if sg is None else sg.std_deg,
                    blind=blind, note=note,
                )
                self.undo_stack.append(("label", sid, ev))
                if self.unsure_cb.value:
                    s.ws.store.add_flag(sid, "unsure", who, note)
                    self.undo_stack.append(("flag", sid, "unsure"))
            except (CpdError, ValueError) as err:
                s.notify("Label not saved", str(err), color="red")
                return None
            self.revealed = True
            with s.quiet():
                self.note_text.value = ""
                self.unsure_cb.value = False
        s.emit(EventKind.LABELS)
        msg = f"#{sid}: {angle_deg}° {self.direction_dd.value}"
        if sg is not None and blind:
            msg += f" (model said {sg.angle_deg:.0f}° ± {sg.std_deg or 0:.0f}°)"
        s.notify("Labelled", msg, color="green", auto_close=2)
        if self.auto_cb.value and nxt is not None:
            s.go_to(nxt)
        else:
            self.refresh_suggestion()
        return ev

    def _next_after_label(self, sid: int) -> int | None:
        b = self.s.browser
        if b.filter_key == "queue":
            return self.s.ws.next_useful(exclude={sid})
        ids = b.filter_ids
        if sid in ids:
            j = ids.index(sid)
            return ids[j + 1] if j + 1 < len(ids) else None
        return b.neighbour(+1, of=sid)

    def undo(self) -> None:
        """Undo this browser's last label or flag (walks back; another browser's work is safe)."""
        s = self.s
        with s.lock:
            if not self.undo_stack:
                s.notify("Nothing to undo", "No label or flag from this browser yet.", auto_close=3)
                return
            who = self._who()
            if who is None:
                return
            kind, sid, what = self.undo_stack.pop()
            if kind == "label":
                done = s.ws.store.undo_label(sid, who, expected_event_id=int(what))
                if done is None:
                    s.notify("Not undone", f"Scan #{sid} was relabelled meanwhile (by another browser?).", color="yellow")
                else:
                    s.notify("Undone", f"#{sid}: label {done.angle_deg}° {done.direction} retracted", auto_close=3)
            else:
                s.ws.store.add_flag(sid, "clear", who, "undo", clears=str(what))
                s.notify("Undone", f"#{sid}: flag {what} cleared", auto_close=3)
        s.emit(EventKind.LABELS)
        if sid != s.scan_id:
            s.go_to(sid)
        else:
            self.refresh_suggestion()

    def flag_bad(self, reason: str) -> None:
        """Flag the shown scan as a bad scan with a reason."""
        s = self.s
        sid = s.scan_id
        who = self._who() if sid is not None else None
        if sid is None or who is None:
            return
        reason = (reason or "").strip() or "no reason given"
        s.ws.store.add_flag(sid, "bad_scan", who, reason)
        self.undo_stack.append(("flag", sid, "bad_scan"))
        with s.quiet():
            self.bad_reason.value = ""
        s.emit(EventKind.LABELS)
        s.notify("Flagged", f"#{sid} flagged bad scan: {reason}", color="orange", auto_close=3)

    def clear_flags(self) -> None:
        """Clear the shown scan's flags (unsure, bad scan)."""
        s = self.s
        sid = s.scan_id
        who = self._who() if sid is not None else None
        if sid is None or who is None:
            return
        s.ws.store.add_flag(sid, "clear", who)
        s.emit(EventKind.LABELS)


__all__ = ["ANNOTATOR_KEY", "HOTKEYS", "LabelPanel"]
