"""The Tools tab: click-to-measure (point, distance, point to bolt-top plane), screenshot and scene
exports, the labels CSV, and scan upload."""

from __future__ import annotations

import contextlib
import logging
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from cpd_viewer.errors import CpdError
from cpd_viewer.gui.events import EventKind
from cpd_viewer.gui.picking import distance_mm, nearest_to_ray, point_to_plane_mm, ray_to_frame
from cpd_viewer.gui.uploads import UploadRefused, check_upload, hide_toast, safe_upload_name, user_message

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session

log = logging.getLogger(__name__)

PICK_MODES = ("Off", "Point coordinates", "Distance (2 points)", "Point to bolt-top plane")
PICK_NODES = ("/scan/picks/m", "/scan/picks/lines")


class ToolsTab:
    """Measurement, export and upload widgets. State: the picked points (scan frame, mm)."""

    def __init__(self, session: Session) -> None:
        self.s = session
        self.picks: list[np.ndarray] = []
        g = session.gui
        u = session.user
        self.pick_dd = g.add_dropdown("Click mode", PICK_MODES, initial_value="Off")
        self.pick_md = g.add_markdown("_Choose a click mode, then click a point in the 3D view._")
        self.clear_picks_btn = g.add_button("Clear measurements")
        g.add_divider()
        self.shot_w = g.add_number("PNG width", 1280, min=64, max=4096, step=1, hint="pixels of the exported image")
        self.shot_h = g.add_number("PNG height", 720, min=64, max=4096, step=1)
        self.shot_btn = g.add_button(
            "Screenshot (PNG)", icon=viser.Icon.PHOTO, hint="this view, as on screen, at the size above"
        )
        self.csv_btn = g.add_button("Export labels + features (CSV)", icon=viser.Icon.TABLE_EXPORT)
        self.viser_btn = g.add_button("Export scene (.viser)", icon=viser.Icon.FILE_EXPORT)
        self.html_btn = g.add_button("Export scene (HTML)", icon=viser.Icon.WORLD_WWW)
        g.add_divider()
        self.upload_btn = g.add_upload_button("Upload scan", icon=viser.Icon.UPLOAD, hint="PLY, PCD, XYZ, NPY, LAS…")
        self.pick_dd.on_update(lambda e: u(self.clear_picks))
        self.clear_picks_btn.on_click(lambda e: self.clear_picks())

        # viser callbacks return None: these drop what the actions return (for tests and scripts)
        def shot(_: Any) -> None:
            self.screenshot(*self.shot_size())

        def export_csv(_: Any) -> None:
            self.export_csv()

        def export_viser(_: Any) -> None:
            self.export_scene("viser")

        def export_html(_: Any) -> None:
            self.export_scene("html")

        def upload(_: Any) -> None:
            self.upload(self.upload_btn.value.name, self.upload_btn.value.content)

        self.shot_btn.on_click(shot)
        self.csv_btn.on_click(export_csv)
        self.viser_btn.on_click(export_viser)
        self.html_btn.on_click(export_html)
        self.upload_btn.on_upload(upload)

    # -- measuring -----------------------------------------------------------------------------
    def on_scene_click(self, event: viser.SceneClickEvent) -> None:
        """A click in the 3D view (picks only when a click mode is on)."""
        if self.pick_dd.value == "Off":
            return
        o, d = ray_to_frame(self.s.T_world_scan, event.ray_origin, event.ray_direction)
        self.pick_ray(o, d)

    def pick_ray(self, origin_scan: np.ndarray, direction_scan: np.ndarray) -> np.ndarray | None:
        """Pick the displayed point nearest a scan-frame ray and update the measurement readout.

        Args:
            origin_scan: (3,) ray origin, scan frame, mm.
            direction_scan: (3,) unit ray direction, scan frame.

        Returns:
            The picked point (3,) or None when no visible point is within 5 mm of the ray.
        """
        s = self.s
        best: tuple[float, np.ndarray, str] | None = None
        for key, (pts, _node) in list(s.ctx.shown.items()):
            if not s.layers.layer_visible.get(key, False) or len(pts) == 0:
                continue
            hit = nearest_to_ray(pts, origin_scan, direction_scan, max_distance_mm=5.0)
            if hit is not None and (best is None or hit[1] < best[0]):
                best = (hit[1], pts[hit[0]], key)
        if best is None:
            self.pick_md.content = "_No point near the click (only visible layers are picked)._"
            return None
        p = best[1]
        if self.pick_dd.value.startswith("Distance"):
            self.picks = (self.picks + [p])[-2:]
        else:
            self.picks = [p]
        self._show_picks(best[2])
        return p

    def _show_picks(self, layer: str) -> None:
        s = self.s
        mode = self.pick_dd.value
        p = self.picks[-1]
        T = s.result.registration.T_scan_template if s.result is not None and s.result.registration else None
        lines = [f"Picked on **{layer}**", f"- scan frame: ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) mm"]
        if T is not None:
            q = (p - T[:3, 3]) @ T[:3, :3]
            lines.append(f"- template frame: ({q[0]:.3f}, {q[1]:.3f}, {q[2]:.3f}) mm")
        segs: list[np.ndarray] = []
        if mode.startswith("Distance") and len(self.picks) == 2:
            a, b = self.picks
            lines.append(
                f"- **distance {distance_mm(a, b):.3f} mm** (Δ {b[0] - a[0]:.3f}, {b[1] - a[1]:.3f}, {b[2] - a[2]:.3f})"
            )
            segs.append(np.stack([a, b]))
        elif mode.startswith("Point to"):
            pl = s.result.plane if s.result is not None else None
            if pl is None:
                lines.append("- no bolt-top plane in this run")
            else:
                d = point_to_plane_mm(p, pl.normal, pl.offset)
                lines.append(f"- **{d:+.3f} mm** from the bolt-top plane (+ is above it)")
                segs.append(np.stack([p, pl.project(p[None])[0]]))
        self.pick_md.content = "\n".join(lines)
        pts = np.asarray(self.picks, np.float32)
        s.scene.add_point_cloud(
            PICK_NODES[0], pts, (230, 0, 120), point_size=2.0, precision="float32", point_shape="circle"
        )
        if segs:
            s.scene.add_line_segments(
                PICK_NODES[1], np.asarray(segs, np.float32), (230, 0, 120), thickness=3.0, thickness_units="screen"
            )
        else:
            with contextlib.suppress(Exception):
                s.scene.remove_by_name(PICK_NODES[1])

    def clear_picks(self) -> None:
        """Forget the picked points and remove their markers."""
        self.picks = []
        for n in PICK_NODES:
            with contextlib.suppress(Exception):
                self.s.scene.remove_by_name(n)
        self.pick_md.content = (
            "_Click a point in the 3D view._"
            if self.pick_dd.value != "Off"
            else "_Choose a click mode, then click a point in the 3D view._"
        )

    # -- exports -------------------------------------------------------------------------------
    def shot_size(self) -> tuple[int, int]:
        """(height, width) of the PNG export, clamped to 64..4096 pixels."""

        def px(v: object, default: int) -> int:
            try:
                return int(min(4096, max(64, round(float(v)))))  # type: ignore[arg-type]
            except (TypeError, ValueError):
                return default

        return px(self.shot_h.value, 720), px(self.shot_w.value, 1280)

    def screenshot(self, height: int = 720, width: int = 1280, timeout: float = 60.0) -> bytes | None:
        """Render this browser's view to a PNG and download it; returns the PNG bytes."""
        from cpd_viewer.gui.exports import png_bytes

        s = self.s
        client = s.target_client()
        if client is None:
            s.notify("Screenshot", "No browser connected to render it.", color="yellow")
            return None
        try:
            img = client.get_render(height, width, transport_format="png", timeout=timeout)
        except TimeoutError:
            s.notify("Screenshot failed", f"The browser did not render within {timeout:.0f} s.", color="red")
            return None
        data = png_bytes(img)
        s.download(f"cpd_scan{s.scan_id}_{time.strftime('%Y%m%d-%H%M%S')}.png", data)
        return data

    def export_csv(self) -> bytes | None:
        """Download the labels and features CSV of the workspace."""
        s = self.s
        try:
            data = s.ws.export_labels_csv_bytes()
        except CpdError as err:
            s.notify("Export failed", str(err), color="red")
            return None
        s.download(f"{s.ws.settings.name}_labels.csv", data)
        return data

    def export_scene(self, kind: str) -> bytes | None:
        """Download the shown scan and layers as a ``.viser`` recording or an HTML page (``kind``)."""
        from cpd_viewer.gui.exports import static_scene

        s = self.s
        cam = None
        if s.client is not None:
            with contextlib.suppress(Exception):
                cam = (np.asarray(s.client.camera.position), np.asarray(s.client.camera.look_at))
        try:
            data, html = static_scene(
                s.scan,
                s.result,
                s.ws.template.nominal_T_scan_template,
                visible=dict(s.layers.layer_visible),
                budget=min(s.ctx.budget, 300_000),
                camera=cam,
            )
        except Exception as err:  # noqa: BLE001 - an export failure is a notification
            log.exception("scene export failed")
            s.notify("Export failed", str(err), color="red")
            return None
        name = f"cpd_scan{s.scan_id}"
        if kind == "html":
            out = html.encode("utf-8")
            s.download(f"{name}.html", out)
        else:
            out = data
            s.download(f"{name}.viser", out)
        return out

    # -- upload --------------------------------------------------------------------------------
    def _upload_notice(
        self, toast: str | None, title: str, body: str, *, color: str | None, auto_close: float | None = 10.0
    ) -> None:
        """One message per upload: viser's own upload toast (which says 'uploaded successfully'
        whatever the outcome) is closed, and this notice says what happened."""
        s = self.s
        if toast is not None and s.client is not None:
            hide_toast(s.client._websock_connection, toast)  # noqa: SLF001
        s.notify(title, body, color=color, auto_close=auto_close)

    def upload(self, name: str, content: bytes) -> int | None:
        """Import an uploaded scan and show it; returns its scan id.

        The name is reduced to a safe file name inside the workspace; the app's size and
        scan-count limits apply; the outcome is one message that names the user's file (never a
        server path), shown in place of the browser's upload notification.
        """
        s = self.s
        ws = s.ws
        guard = s.context.upload_guard
        toast = guard.toast_id(s.client.client_id, name) if guard is not None and s.client is not None else None
        try:
            check_upload(name, len(content), ws.store.counts().total, s.context.limits)
            stored = safe_upload_name(name)
        except UploadRefused as err:
            self._upload_notice(toast, "Upload refused", str(err), color="red")
            return None
        try:
            res = ws.import_upload(stored, content)
        except CpdError as err:
            self._upload_notice(toast, "Upload failed", user_message(str(err), name, stored), color="red")
            return None
        if res.errors:
            self._upload_notice(toast, "Upload failed", user_message(res.errors[0], name, stored), color="red")
            return None
        ids = res.added or res.existing
        sid = ids[0] if ids else None
        s.emit(EventKind.LABELS)
        self._upload_notice(toast, "Uploaded", f"{name}: {res.summary()}", color="green", auto_close=4)
        if sid is not None:
            s.go_to(sid)
        return sid


__all__ = ["PICK_MODES", "ToolsTab"]
