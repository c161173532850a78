"""The Template tab: see the template's regions over a scan, move them by hand, check it live,
save it as a new version.

The scan is the current one or a reference scan loaded here. The template is the scan's
fastener type's (``Workspace.template_of``). Pick a region; drag its gizmo in the 3D view
(viser's transform controls: move and rotate) or type its move, yaw and growth; every change
re-runs the template check on the scan in this tab's own latest-request-wins worker
(``templates.check.check_scan``: rod points, leaked part points, points off the clip, the
verdict and its reasons) and redraws the regions, the rod points and the leaked ones.
"Save as new version" writes the edited template to ``WORKSPACE/templates/<name>-v<N>`` (the
old directory stays) and maps the fastener type to it: features computed from then on record
that version, and the type's older ones are recomputed on demand.
"""

from __future__ import annotations

import contextlib
import logging
import math
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
import viser.transforms as vtf

from cpd_viewer.errors import CpdError, one_line
from cpd_viewer.gui.draw import region_edges
from cpd_viewer.gui.events import EventKind
from cpd_viewer.gui.worker import LatestWorker, Ticket
from cpd_viewer.templates.edit import handle_point, movable, moved, saved_version_dir, with_region

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session
    from cpd_viewer.templates.check import ScanCheck

log = logging.getLogger(__name__)

ROOT = "/scan/template_edit"
"""Scene node of the tab's drawing (a frame at the registered template pose)."""
SOURCES = ("Current scan", "Reference scan")
BOLT_TOP = "bolt_top (plane region)"
REGION_RGB, SELECTED_RGB, ROD_RGB, LEAK_RGB = (120, 120, 230), (255, 140, 0), (30, 150, 60), (230, 20, 20)


def _pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    se3 = vtf.SE3.from_matrix(np.asarray(T, float))
    return se3.rotation().wxyz, se3.translation()


def _yaw_rotation(yaw_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class TemplateTab:
    """Region editing and the live check. State: the base template, each region's edit
    (rotation, translation, growth), the reference scan, the last check."""

    def __init__(self, session: Session) -> None:
        self.s = session
        self.base: Any = None
        self.edits: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        self.reference: Any = None
        self.reference_name = ""
        self.last: ScanCheck | None = None
        self.checks = 0
        self.worker = LatestWorker(f"cpd-template-{session.id}", on_error=self._error)
        g = session.gui
        u = session.user
        self.live_cb = g.add_checkbox(
            "Show and check live",
            False,
            hint="draw the regions, rod and leaked points over the scan and re-check on every change "
            "(off: nothing of this tab is drawn or computed; an edit turns it on)",
        )
        self.info_md = g.add_markdown("_The template of the scan shown._")
        self.source_dd = g.add_dropdown("Check on", SOURCES, initial_value=SOURCES[0])
        self.ref_btn = g.add_upload_button(
            "Load a reference scan",
            icon=viser.Icon.UPLOAD,
            hint="a scan of a fastener of this type (not imported into the workspace)",
        )
        self.region_dd = g.add_dropdown("Region", ("(none)",), initial_value="(none)")
        self.move_vec = g.add_vector3(
            "Move (mm)",
            (0.0, 0.0, 0.0),
            step=0.5,
            hint="translation of the region, template frame (x along the rail, z up)",
        )
        self.yaw_num = g.add_number("Rotate about z (deg)", 0.0, step=0.5, min=-180.0, max=180.0)
        self.grow_num = g.add_number(
            "Grow (mm)", 0.0, step=0.25, min=-50.0, max=50.0, hint="every side out by this (negative: in)"
        )
        self.gizmo_cb = g.add_checkbox("Gizmo in the 3D view", True, hint="drag the region: arrows move, rings rotate")
        self.check_md = g.add_markdown("")
        self.reset_btn = g.add_button("Reset this region", icon=viser.Icon.ARROW_BACK_UP)
        self.save_btn = g.add_button(
            "Save as new version",
            color="orange",
            icon=viser.Icon.DEVICE_FLOPPY,
            hint="writes WORKSPACE/templates/<name>-v<N>; the old version stays",
        )
        self.gizmo: Any = None
        self.region_dd.on_update(lambda e: u(self.select, self.region_dd.value))
        for h in (self.move_vec, self.yaw_num, self.grow_num):
            h.on_update(lambda e: u(self.widgets_changed))
        self.gizmo_cb.on_update(lambda e: u(self._place_gizmo))
        self.live_cb.on_update(lambda e: u(self.live_changed))
        self.source_dd.on_update(lambda e: u(self._source_changed))

        def load_reference(_: Any) -> None:  # viser callbacks return None
            self.load_reference(self.ref_btn.value.name, self.ref_btn.value.content)

        self.ref_btn.on_upload(load_reference)
        self.reset_btn.on_click(lambda e: self.reset_region())

        def save_version(_: Any) -> None:
            self.save_version()

        self.save_btn.on_click(save_version)

    # -- the template and its regions ------------------------------------------------------------
    def _template(self):
        sid = self.s.scan_id
        return self.s.ws.template_of(sid) if sid is not None else self.s.ws.template

    def region_names(self) -> tuple[str, ...]:
        """The dropdown's options: each removal region (numbered when names repeat), the bolt-top region."""
        names = [r.name for r in self.base.crop_boxes]
        out = [n if names.count(n) == 1 else f"{n} #{i}" for i, n in enumerate(names)]
        return (*out, BOLT_TOP)

    def _index(self, label: str) -> int | None:
        if self.base is None or label not in self.region_names():
            return None
        i = self.region_names().index(label)
        return -1 if i == len(self.base.crop_boxes) else i

    def _base_region(self, i: int):
        return self.base.bolt_top_box if i == -1 else self.base.crop_boxes[i]

    @property
    def selected(self) -> int | None:
        """Index of the selected region (-1: the bolt-top region), or None."""
        return self._index(str(self.region_dd.value))

    def draft(self):
        """The base template with every edit applied (named ``<name> (edit)``: no stage of a run of
        the base template is reused for it)."""
        tpl = self.base
        for i, (R, t, grow) in sorted(self.edits.items()):
            tpl = with_region(tpl, i, moved(self._base_region(i), R, t, grow))
        return tpl

    def scan_changed(self, result: Any = None) -> None:
        """The session shows another scan (or the type's template changed): start from its
        template. ``result``: the session's pipeline result of it (checked without a new run)."""
        tpl = self._template()
        if self.base is None or tpl is not self.base:
            self.base = tpl
            self.edits = {}
            with self.s.quiet():
                names = self.region_names()
                self.region_dd.options = names
                self.region_dd.value = names[0]  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self._sync_widgets()
        self.info_md.content = self._info()
        if self.live:
            self.request_check(result)

    @property
    def live(self) -> bool:
        """Whether the tab draws and checks (``live_cb``)."""
        return bool(self.live_cb.value)

    def _go_live(self, *, check: bool = True) -> None:
        """An edit in the tab turns it on and checks the draft (``check=False``: the caller's edit
        requests the check itself; the caller draws its edit)."""
        if not self.live:
            with self.s.quiet():
                self.live_cb.value = True  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            s = self.s
            if check:
                self.request_check(s.result if s.loaded_id == s.scan_id else None)

    def _source_changed(self) -> None:
        self._go_live()
        self.request_check()

    def live_changed(self) -> None:
        """On: draw and check the current draft; off: remove what the tab drew, check nothing."""
        if self.live:
            self._place_gizmo()
            s = self.s
            self.request_check(s.result if s.loaded_id == s.scan_id else None)
            return
        with contextlib.suppress(Exception):
            if self.gizmo is not None:
                self.gizmo.remove()
        self.gizmo = None
        with contextlib.suppress(Exception):
            self.s.scene.remove_by_name(ROOT)
        self.check_md.content = "_Turn on 'Show and check live' to see the check._"

    def _info(self) -> str:
        t = self.base
        fp = self.s.ws.type_templates.fingerprint(t.name) if t.name in self.s.ws.fastener_types else None
        where = t.path if t.path is not None else "(shipped)"
        return f"**{t.name}** ({len(t.crop_boxes)} removal regions) -- `{where}`" + (f", version `{fp}`" if fp else "")

    def select(self, label: str) -> None:
        """Choose the region to edit (turns the tab on)."""
        self._go_live()
        self._sync_widgets()
        self._place_gizmo()
        self._draw_regions()

    def _sync_widgets(self) -> None:
        i = self.selected
        R, t, grow = (
            self.edits.get(i, (np.eye(3), np.zeros(3), 0.0)) if i is not None else (np.eye(3), np.zeros(3), 0.0)
        )
        with self.s.quiet():
            self.move_vec.value = (float(t[0]), float(t[1]), float(t[2]))  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.yaw_num.value = round(math.degrees(math.atan2(R[1, 0], R[0, 0])), 3)  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.grow_num.value = float(grow)  # type: ignore[misc]  # viser's value setter: mypy sees it read-only

    # -- edits -----------------------------------------------------------------------------------
    def widgets_changed(self) -> None:
        """Move / yaw / grow typed: the selected region's edit (yaw replaces a gizmo's tilt)."""
        i = self.selected
        if i is None:
            return
        self._go_live(check=False)  # set_edit checks
        R = _yaw_rotation(float(self.yaw_num.value))
        self.set_edit(i, R, np.asarray(self.move_vec.value, float), float(self.grow_num.value))
        self._place_gizmo()

    def gizmo_moved(self, position: Any, wxyz: Any) -> None:
        """The gizmo was dragged to ``position``/``wxyz`` (template frame): the selected region follows."""
        i = self.selected
        if i is None:
            return
        h = handle_point(self._base_region(i))
        R = vtf.SO3(np.asarray(wxyz, float)).as_matrix()
        grow = self.edits.get(i, (None, None, 0.0))[2]
        self.set_edit(i, R, np.asarray(position, float) - h, float(grow))
        self._sync_widgets()

    def set_edit(self, i: int, R: np.ndarray, t: np.ndarray, grow_mm: float) -> None:
        """Edit region ``i`` (-1: the bolt-top region) and check the result."""
        region = self._base_region(i)
        if not movable(region) and (np.any(t != 0) or not np.allclose(R, np.eye(3))):
            self.s.notify("Region not moved", f"{region.name} follows its part: grow it instead", color="yellow")
            return
        try:
            moved(region, R, t, grow_mm)
        except ValueError as err:
            self.s.notify("Region not changed", one_line(err), color="yellow")
            return
        self.edits[i] = (np.asarray(R, float), np.asarray(t, float), float(grow_mm))
        self._draw_regions()
        self.request_check()

    def reset_region(self) -> None:
        """Undo the selected region's edits."""
        i = self.selected
        if i is not None:
            self.edits.pop(i, None)
            self._sync_widgets()
            self._place_gizmo()
            self._draw_regions()
            self.request_check()

    # -- the scan checked ------------------------------------------------------------------------
    def load_reference(self, name: str, content: bytes) -> None:
        """A reference scan uploaded here (read, not imported): the check runs on it."""
        from cpd_viewer.io import load_scan

        suffix = Path(name).suffix.lower() or ".ply"
        try:
            with tempfile.TemporaryDirectory() as d:
                f = Path(d) / f"reference{suffix}"
                f.write_bytes(content)  # a private temporary file, read once here
                self.reference = load_scan(f)
        except (CpdError, OSError, ValueError) as err:
            self.s.notify("Reference scan not loaded", f"{name}: {one_line(err)}", color="red")
            return
        self.reference_name = name
        self._go_live()
        with self.s.quiet():
            self.source_dd.value = SOURCES[1]  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
        self.request_check()

    def _scan(self):
        if self.source_dd.value == SOURCES[1] and self.reference is not None:
            return self.reference, self.reference_name
        return self.s.scan, f"scan {self.s.scan_id}"

    def request_check(self, result: Any = None) -> Ticket | None:
        """Check the current draft on the scan (latest request wins); ``result``: the session's
        run of the unedited template on the current scan, reused when it applies."""
        scan, name = self._scan()
        if not self.live or scan is None or self.base is None or self.s.closed:
            return None
        reuse = (
            result
            if (
                result is not None and not self.edits and scan is self.s.scan and result.template_name == self.base.name
            )
            else None
        )
        self.check_md.content = "_checking..._"
        return self.worker.submit(self._check_job, self.draft(), scan, name, self.s.cfg, reuse)

    def _check_job(self, ticket: Ticket, draft: Any, scan: Any, name: str, cfg: Any, result: Any) -> None:
        from cpd_viewer.templates.check import check_result, check_scan

        if result is not None:
            res = check_result(draft, result, name=name)
        else:
            if self.edits:  # no stage of a run of the base template is reused for the edited one
                draft = replace(draft, name=f"{draft.name} (edit)")
            res = check_scan(draft, scan, cfg, name=name)
        if ticket.stale or self.s.closed:
            return
        self.last = res
        self.checks += 1
        self._draw_check(res)
        self.check_md.content = self._check_markdown(res)

    @staticmethod
    def _check_markdown(c: ScanCheck) -> str:
        m = c.metrics
        reg, rod, leak = m.get("registration", {}), m.get("rod", {}), m.get("leakage", {})
        lines = [
            f"**{c.status.upper()}** on {c.scan}",
            f"- rod points **{rod.get('points_full', 0)}** (off the clip {rod.get('off_clip', 0)})",
            f"- leaked part points **{leak.get('points_full', 0)}** "
            + ", ".join(f"{k} {v}" for k, v in (leak.get("by_part_full") or {}).items() if v),
            (
                f"- fitness {reg.get('fitness', float('nan')):.3f}, RMSE {reg.get('rmse_mm', float('nan')):.3f} mm, "
                f"coverage {m.get('coverage', {}).get('fraction', float('nan')):.0%}"
            ),
        ]
        lines += [f"- _{r}_" for r in c.reasons[:6]]
        return "\n".join(lines)

    # -- drawing ---------------------------------------------------------------------------------
    def _frame(self, T: np.ndarray | None) -> None:
        if T is None:
            return
        wxyz, pos = _pose(T)
        self.s.scene.add_frame(ROOT, show_axes=False, wxyz=wxyz, position=pos)

    def _T(self) -> np.ndarray | None:
        c = self.last
        if c is not None and c.T_scan_template is not None:
            return c.T_scan_template
        r = self.s.result
        return r.registration.T_scan_template if r is not None and r.registration is not None else None

    def _draw_regions(self) -> None:
        if self.base is None or not self.live:
            return
        self._frame(self._T())
        d = self.draft()
        i = self.selected
        regs = list(d.crop_boxes) + [d.bolt_top_box]
        sel = len(d.crop_boxes) if i == -1 else i
        others = [r for k, r in enumerate(regs) if k != sel]
        scene = self.s.scene
        scene.add_line_segments(
            f"{ROOT}/regions", region_edges(others), REGION_RGB, thickness=1.0, thickness_units="screen"
        )
        if sel is not None:
            scene.add_line_segments(
                f"{ROOT}/selected", region_edges([regs[sel]]), SELECTED_RGB, thickness=2.5, thickness_units="screen"
            )

    def _draw_check(self, c: ScanCheck) -> None:
        if not self.live:
            return
        self._frame(self._T())
        self._draw_regions()
        v = c.view
        if v is None:
            return
        size = self.s.ctx.point_size_mm * 1.4
        scene = self.s.scene
        rod = v.rod[:: max(1, len(v.rod) // 60_000)]
        scene.add_point_cloud(
            f"{ROOT}/rod",
            np.ascontiguousarray(rod, np.float32),
            ROD_RGB,
            point_size=size,
            precision="float32",
            point_shape="circle",
        )
        scene.add_point_cloud(
            f"{ROOT}/leaked",
            np.ascontiguousarray(v.leaked, np.float32).reshape(-1, 3),
            LEAK_RGB,
            point_size=size * 2.0,
            precision="float32",
            point_shape="circle",
        )
        if self.gizmo is None:
            self._place_gizmo()

    def _place_gizmo(self) -> None:
        i = self.selected
        with contextlib.suppress(Exception):
            if self.gizmo is not None:
                self.gizmo.remove()
        self.gizmo = None
        if not self.live or i is None or not self.gizmo_cb.value or self.base is None:
            return
        if not movable(self._base_region(i)):
            return
        self._frame(self._T())
        R, t, _ = self.edits.get(i, (np.eye(3), np.zeros(3), 0.0))
        h = handle_point(self._base_region(i)) + t
        self.gizmo = self.s.scene.add_transform_controls(
            f"{ROOT}/gizmo", scale=40.0, wxyz=vtf.SO3.from_matrix(R).wxyz, position=h, depth_test=False
        )
        g = self.gizmo
        g.on_update(lambda e: self.s.user(self.gizmo_moved, g.position, g.wxyz))

    # -- saving ----------------------------------------------------------------------------------
    def save_version(self) -> Path | None:
        """Write the edited template as a new version and map its fastener type to it."""
        from cpd_viewer.template import save_template

        if self.base is None:
            return None
        if not self.edits:
            self.s.notify("Nothing to save", "no region was changed", color="yellow")
            return None
        ws = self.s.ws
        out = saved_version_dir(ws.root / "templates", self.base.name)
        try:
            draft = self.draft()
            draft = replace(draft, path=None, meta={**draft.meta, "edited_from": str(self.base.path or "(shipped)")})
            save_template(draft, out)
            ws.add_template(self.base.name, out)
        except (CpdError, OSError, ValueError) as err:
            self.s.notify("Template not saved", one_line(err), color="red")
            return None
        self.s.notify(
            "Template saved",
            f"{self.base.name} -> {out} (the old version stays); features of this type are recomputed with it",
            color="green",
        )
        self.base = None
        self.s.emit(EventKind.CONFIG)  # every session re-runs with the new version (this one too)
        return out

    def _error(self, err: BaseException) -> None:
        if not self.s.closed:
            self.check_md.content = f"**check failed**: {one_line(err)}"
            log.warning("template check: %s", err)

    def close(self) -> None:
        """Stop the worker."""
        self.worker.close(timeout=2.0)


__all__ = ["BOLT_TOP", "ROOT", "SOURCES", "TemplateTab"]
