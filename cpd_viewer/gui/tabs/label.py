"""Labelling (main panel): the model's suggestion, angle buttons and hotkeys, direction, unsure,
bad-scan flags, notes, auto-advance, blind mode, undo, the annotator and the scan's history."""

from __future__ import annotations

import contextlib
import html
import logging
from typing import TYPE_CHECKING, Any

import viser

from cpd_viewer.errors import CpdError
from cpd_viewer.featuresets import is_relative
from cpd_viewer.gui import panels
from cpd_viewer.gui.events import EventKind
from cpd_viewer.store import ANGLES_DEG
from cpd_viewer.store.agreement import annotator_labels_of, likely_direction, other_label

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session

log = logging.getLogger(__name__)

HOTKEYS = (
    "Hotkeys (click the 3D view first): **0-6** label 0°…270° · **N** next · **B** previous · "
    "**M** next most useful · **Z** undo · **U** toggle unsure · **T** toggle tighten/loosen · Ctrl+K palette"
)
ANNOTATOR_KEY = "cpd_viewer.annotator"
"""Browser localStorage key of the annotator name this browser used last."""


def conflict_markdown(scan_id: int, mine: tuple[int, str] | None, others: dict[str, tuple[int, str]]) -> str:
    """What other annotators said about the scan: a conflict when it differs from this
    annotator's own label, else a note (so nobody relabels it unaware)."""
    if not others:
        return ""
    said = ", ".join(f"**{w}** {a}° {d}" for w, (a, d) in sorted(others.items()))
    if mine is None:
        return f"ℹ Already labelled on #{scan_id} by {said}."
    differ = {w: v for w, v in others.items() if v != mine}
    if not differ:
        return f"_Same label as {', '.join(sorted(others))}._"
    said = ", ".join(f"**{w}** {a}° {d}" for w, (a, d) in sorted(differ.items()))
    return f"⚠ **Conflict** on #{scan_id}: you said {mine[0]}° {mine[1]}, {said} (in the review queue)."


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
            self.unsure_cb = g.add_checkbox(
                "Unsure", False, hint="This scan's unsure flag (U): set on the scan shown when you press it"
            )
            self.auto_cb = g.add_checkbox("Auto-advance", True, hint="Go to the next scan after labelling")
            self.blind_cb = g.add_checkbox(
                "Blind mode", False, hint="Hide the model's suggestion until the label is in"
            )
            self.undo_btn = g.add_button("Undo last action", icon=viser.Icon.ARROW_BACK_UP)
            self.last_md = g.add_markdown("")
            """What the last label stored (a routine label says it here, not in a toast: a toast's
            animation costs a software-rendered browser ~80 ms before the next scan is drawn)."""
            with g.add_folder("Reference", expand_by_default=False):
                self.reference_md = g.add_markdown("")
                self.reference_btn = g.add_button(
                    "Mark as its fastener's reference",
                    icon=viser.Icon.ANCHOR,
                    hint="The reference-relative feature sets (rel-top, rel-gap) measure "
                    "the change since this scan; its state is its label",
                )
            with g.add_folder("Flag", expand_by_default=False):
                self.bad_reason = g.add_text("Bad scan reason", "")
                self.bad_btn = g.add_button("Flag bad scan", color="red", icon=viser.Icon.FLAG)
                self.clear_btn = g.add_button("Clear flags", icon=viser.Icon.FLAG_OFF)
            self.annotator_text = g.add_text(
                "Annotator",
                annotator or "",
                disabled=annotator_fixed,
                hint="Your name: stored with every label and flag",
            )
        with g.add_folder("History", expand_by_default=True):
            self.conflict_md = g.add_markdown("")
            self.history_md = g.add_markdown("")
        g.add_markdown(HOTKEYS)
        u = session.user

        def label(_: Any) -> None:  # viser callbacks return None
            self.label(int(self.angle_group.value))

        self.angle_group.on_click(label)
        self.undo_btn.on_click(lambda e: self.undo())
        self.bad_btn.on_click(lambda e: self.flag_bad(self.bad_reason.value))
        self.clear_btn.on_click(lambda e: self.clear_flags())
        self.reference_btn.on_click(lambda e: self.mark_reference())
        self.blind_cb.on_update(lambda e: u(self.refresh_suggestion))
        self.unsure_cb.on_update(lambda e: u(self.set_unsure, bool(self.unsure_cb.value)))
        self.annotator_text.on_update(lambda e: u(self._remember_annotator))
        self.commands = self._build_commands()

    def _build_commands(self) -> list[Any]:
        g, s = self.s.gui, self.s
        commands = []
        for i, a in enumerate(ANGLES_DEG):
            c = g.add_command(f"Label {a}°", hotkey=str(i), description=f"state {i + 1}")  # type: ignore[arg-type]

            def label_as(_: Any, a: int = a) -> None:  # viser callbacks return None
                self.label(a)

            c.on_trigger(label_as)
            commands.append(c)
        for label, key, fn in (
            ("Next scan", "N", lambda e: s.browser.next()),
            ("Previous scan", "B", lambda e: s.browser.previous()),
            ("Next most useful scan", "M", lambda e: s.browser.next_useful()),
            ("Undo last action", "Z", lambda e: self.undo()),
            ("Toggle unsure", "U", lambda e: self.toggle_unsure()),
            ("Toggle tighten / loosen", "T", lambda e: self._toggle_direction()),
        ):
            c = g.add_command(label, hotkey=key)  # type: ignore[arg-type]
            c.on_trigger(fn)
            commands.append(c)
        return commands

    # -- small helpers ---------------------------------------------------------------------
    def _toggle_direction(self) -> None:
        self.direction_dd.value = "loosen" if self.direction_dd.value == "tighten" else "tighten"  # type: ignore[misc]  # viser's value setter: mypy sees it read-only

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

    def preset_direction(self, scan_id: int) -> None:
        """The Direction follows the shown scan (its label, its import record, or its fastener's
        nearest labelled scan: ``likely_direction``); unchanged when nothing says."""
        got = likely_direction(self.s.ws.store, scan_id)
        if got is not None and got[0] != self.direction_dd.value:
            with self.s.quiet():
                self.direction_dd.value = got[0]  # type: ignore[misc]  # viser's value setter: mypy sees it read-only

    def show_flags(self, flags: tuple[str, ...]) -> None:
        """The Unsure checkbox follows the shown scan's flag."""
        with self.s.quiet():
            self.unsure_cb.value = "unsure" in flags  # type: ignore[misc]  # viser's value setter: mypy sees it read-only

    def show_history(self, scan_id: int) -> None:
        """The scan's label and flag events, newest first, and other annotators' different labels."""
        st = self.s.ws.store
        self.history_md.content = panels.history_markdown(st.label_history(scan_id), st.flag_history(scan_id))
        by = annotator_labels_of(st, scan_id)
        me = self.annotator
        self.conflict_md.content = conflict_markdown(scan_id, by.get(me), {w: v for w, v in by.items() if w != me})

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
        if (
            s.ws.model_features == "cpd"
            and r is not None
            and r.ok
            and s.loaded_id == sid
            and r.config_hash == s.ws.config_hash
        ):
            feats = r.feature_vector
        try:
            self.suggestion = s.ws.suggestion(sid, feats)
        except (CpdError, ValueError) as err:
            log.warning("suggestion failed: %s", err)
            self.suggestion = None
        sg = self.suggestion
        hidden = bool(self.blind_cb.value) and not self.revealed
        relative_model = is_relative(s.ws.model_features)
        reason = "features not computed yet" if sg is None and rec is not None else ""
        if sg is not None and sg.note:
            reason = sg.note
        self.suggest_md.content = panels.suggestion_markdown(
            None if sg is None else sg.angle_deg,
            None if sg is None else sg.std_deg,
            None if rec is None else rec.version,
            hidden=hidden,
            reason=reason,
            relative_to=None if sg is None else sg.relative_to,
            relative_model=relative_model,
            flags=() if sg is None else sg.flags,
        )
        self.show_reference(sid)

    def show_reference(self, scan_id: int | None) -> None:
        """The shown scan's fastener and its reference scan."""
        s = self.s
        row = None if scan_id is None else s.ws.store.get_scan(scan_id)
        ref = None if scan_id is None else s.ws.reference_of(scan_id)
        self.reference_md.content = panels.reference_markdown(
            None if row is None else row.fastener_id, ref, scan_id, is_relative(s.ws.model_features)
        )

    def mark_reference(self) -> None:
        """Make the shown scan its fastener's reference (its label is the reference state)."""
        s = self.s
        sid = s.scan_id
        who = self._who()
        if sid is None or who is None:
            return
        try:
            ref = s.ws.set_reference(sid, annotator=who)
        except CpdError as err:
            s.notify("No reference", str(err), color="yellow", auto_close=5)
            return
        if is_relative(s.ws.model_features) and s.ws.active_model() is not None:
            with contextlib.suppress(CpdError):
                s.ws.predict_all()
        s.emit(EventKind.MODEL)
        s.notify(
            "Reference",
            f"Scan #{ref.scan_id} ({ref.angle_deg:.0f}°) is fastener {ref.fastener_id}'s reference",
            auto_close=3,
        )
        self.refresh_suggestion()

    # -- intents ---------------------------------------------------------------------------
    def _who(self) -> str | None:
        name = self.annotator
        if not name:
            self.s.notify(
                "Who is labelling?",
                "Type your name in 'Annotator' (Label panel) first: every label and flag is stored with it.",
                color="yellow",
                auto_close=6,
            )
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
            nxt = self.next_after_label(sid)
            prev = s.ws.store.current_label(sid)
            sg = self.suggestion
            blind = bool(self.blind_cb.value) and not self.revealed and sg is not None
            note = (self.note_text.value or "").strip() or None
            try:
                ev = s.ws.store.add_label(
                    sid,
                    int(angle_deg),
                    self.direction_dd.value,
                    who,
                    s.cfg_hash,
                    model_version=None if sg is None else sg.model_version,
                    suggestion_deg=None if sg is None else sg.angle_deg,
                    suggestion_std_deg=None if sg is None else sg.std_deg,
                    blind=blind,
                    note=note,
                )
                self.undo_stack.append(("label", sid, ev))
            except (CpdError, ValueError) as err:
                s.notify("Label not saved", str(err), color="red")
                return None
            self.revealed = True
            with s.quiet():
                self.note_text.value = ""  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
        advancing = bool(self.auto_cb.value) and nxt is not None
        # Auto-advance refreshes this browser's panels for the next scan at once: refreshing them
        # for the labelled one first would only send the page work it throws away.
        s.emit(EventKind.LABELS, refresh_self=not advancing)
        msg = f"#{sid}: {angle_deg}° {self.direction_dd.value}"
        if prev is not None and prev.angle_deg != int(angle_deg):
            msg = f"#{sid} relabelled: {prev.angle_deg}° -> {angle_deg}° {self.direction_dd.value}"
        if sg is not None and blind:
            msg += f" (model said {sg.angle_deg:.0f}° ± {sg.std_deg or 0:.0f}°)"
        self.last_md.content = f"✓ {html.escape(msg)} · **Z** undoes"
        if prev is not None and prev.angle_deg != int(angle_deg):  # a change is worth a toast
            s.notify("Relabelled", msg, color="yellow", auto_close=2)
        others = {
            w: v for w, v in other_label(s.ws.store, sid, who).items() if v != (int(angle_deg), self.direction_dd.value)
        }
        if others:
            s.notify(
                "Conflict",
                f"#{sid}: you said {angle_deg}°, "
                + ", ".join(f"{w} said {a}° {d}" for w, (a, d) in sorted(others.items()))
                + ": it is in the review queue.",
                color="orange",
                auto_close=8,
            )
        if advancing:
            assert nxt is not None
            s.go_to(nxt)
            if nxt not in s.browser.filter_ids:  # the filter is done: say so before the next key
                s.notify(
                    "Filter done",
                    f"No other scan in '{s.browser.filter_title}': #{nxt} is the next unlabelled scan, "
                    "outside it. Look before you label.",
                    color="orange",
                    auto_close=6,
                )
        else:
            if self.auto_cb.value:
                s.notify(
                    "Nothing left here",
                    f"No other scan in '{s.browser.filter_title}' and none unlabelled: choose another filter.",
                    color="green",
                    auto_close=6,
                )
            self.refresh_suggestion()
        return ev

    def next_after_label(self, sid: int) -> int | None:
        """Where auto-advance goes after labelling ``sid``: the next scan of the filter, wrapping
        to its start; when the filter holds nothing else, the next unlabelled scan (never ``sid``)."""
        s = self.s
        b = s.browser
        busy = s.held_by_others() | {sid}
        if b.filter_key == "queue":
            nxt = s.ws.next_useful(exclude=busy)
        else:
            nxt = b.neighbour(+1, of=sid, wrap=True, exclude=busy)
        if nxt is None:
            nxt = next((i for i in s.ws.store.scan_ids("unlabelled") if i not in busy), None)
        return nxt

    def toggle_unsure(self) -> None:
        """U: toggle the unsure flag of the scan shown now (written at once, bound to that scan)."""
        self.set_unsure(not bool(self.unsure_cb.value))

    def set_unsure(self, on: bool) -> None:
        """Raise or lower the shown scan's unsure flag (undo-able)."""
        s = self.s
        with s.lock:
            sid = s.scan_id
            who = self._who() if sid is not None else None
            if sid is None or who is None:
                self.show_flags(() if not on else ("unsure",))
                return
            has = "unsure" in s.ws.store.current_flags(sid)
            if has == on:
                self.show_flags(("unsure",) if on else ())
                return
            if on:
                s.ws.store.add_flag(sid, "unsure", who, (self.note_text.value or "").strip() or None)
                self.undo_stack.append(("flag", sid, "unsure"))
            else:
                s.ws.store.add_flag(sid, "clear", who, "unsure lowered", clears="unsure")
            self.show_flags(("unsure",) if on else ())
        s.emit(EventKind.LABELS)
        s.notify(
            "Unsure" if on else "Not unsure",
            f"#{sid} {'flagged unsure' if on else 'unsure flag lowered'}",
            color="orange" if on else None,
            auto_close=2,
        )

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
                    s.notify(
                        "Not undone", f"Scan #{sid} was relabelled meanwhile (by another browser?).", color="yellow"
                    )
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
            self.bad_reason.value = ""  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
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
