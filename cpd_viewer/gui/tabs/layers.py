"""The Layers tab: stage layers on / off with a legend, colour mode, display budget, point size."""

from __future__ import annotations

import html
import threading
from typing import TYPE_CHECKING, Any

import viser

from cpd_viewer.gui import panels
from cpd_viewer.gui.client_js import RENDERER_KEY, renderer_probe_js, run_js, software_renderer
from cpd_viewer.gui.draw import LAYERS

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session

COLOR_MODES = {
    "Layer colours": "layer",
    "Rod by surface variation": "variation",
    "Centerline by plane distance": "distance",
}
CAMERA_POSITION = (70.0, -250.0, 280.0)
CAMERA_LOOK_AT = (0.0, 10.0, 0.0)


class LayersTab:
    """Which layers are shown (``layer_visible``) and how clouds are sent (the session's draw context)."""

    def __init__(self, session: Session) -> None:
        self.s = session
        self.layer_visible = {layer.key: layer.visible for layer in LAYERS}
        session.ctx.visible = self.layer_visible  # hidden layers are not sent until shown
        g = session.gui
        u = session.user
        self.legend_html = g.add_html(panels.legend_html(self.layer_visible, {}))
        self.layer_cbs: dict[str, Any] = {}
        with g.add_folder("Show layers", expand_by_default=True):
            for layer in LAYERS:
                cb = g.add_checkbox(layer.label, layer.visible, hint=layer.description)

                def set_layer(_: Any, k: str = layer.key) -> None:
                    u(self.set_layer, k)

                cb.on_update(set_layer)
                self.layer_cbs[layer.key] = cb
        self.color_dd = g.add_dropdown("Colour by", tuple(COLOR_MODES), initial_value="Layer colours")
        self.budget_num = g.add_number(
            "Display budget (points)", session.ctx.budget, min=1000, max=5_000_000, step=1000
        )
        self.renderer_md = g.add_markdown("")
        self.exact_cb = g.add_checkbox("Exact (send every point)", False)
        self.size_sl = g.add_slider("Point size (mm)", 0.1, 3.0, 0.1, 0.5)
        self.camera_btn = g.add_button("Reset camera", icon=viser.Icon.CAMERA)
        for h in (self.color_dd, self.budget_num, self.exact_cb, self.size_sl):
            h.on_update(lambda e: u(self.display_changed))
        self.camera_btn.on_click(lambda e: self.reset_camera())

    def set_layer(self, key: str, on: bool | None = None) -> None:
        """Show or hide a layer (``on`` None: follow its checkbox)."""
        s = self.s
        if on is None:
            on = bool(self.layer_cbs[key].value)
        else:
            with s.quiet():
                self.layer_cbs[key].value = on
        self.layer_visible[key] = on
        s.layer_nodes[key].visible = on
        if key == "gap" and on:  # computed on demand: every stage is reused, only the measurement runs
            s.request_update("gap")
        elif on and key in s.ctx.skipped:  # its data was not sent while hidden
            s.ctx.drawn.clear()
            s.request_update("layer")
        self.refresh_legend()

    def refresh_legend(self) -> None:
        """The legend with the points shown per layer."""
        self.legend_html.content = panels.legend_html(self.layer_visible, self.s.ctx.counts)

    def display_changed(self) -> None:
        """Budget, exact, colour mode or point size changed: redraw."""
        ctx = self.s.ctx
        ctx.budget = int(self.budget_num.value)
        ctx.exact = bool(self.exact_cb.value)
        ctx.color_mode = COLOR_MODES.get(self.color_dd.value, "layer")
        ctx.point_size_mm = float(self.size_sl.value)
        self.s.request_update("display")

    def detect_renderer(self, timeout_s: float = 5.0) -> None:
        """Ask the browser which WebGL renderer it has (in a thread: the answer takes a round trip);
        on a software renderer, lower this browser's display budget (``use_renderer``)."""
        client = self.s.client
        if client is None or self.s.context.software_budget is None:
            return

        def ask() -> None:
            run_js(client, renderer_probe_js())
            try:
                name = client.local_storage.get_item(RENDERER_KEY, timeout=timeout_s)
            except Exception:  # noqa: BLE001 - the tab went away or never answers
                return
            if not self.s.closed:
                self.use_renderer(name)

        threading.Thread(target=ask, name=f"cpd-renderer-{self.s.id}", daemon=True).start()

    def use_renderer(self, name: str | None) -> bool:
        """Fit the display budget to the browser's WebGL renderer: a software one gets the app's
        ``software_budget`` (unless the budget was already changed here) and a note saying so.
        Returns whether the budget was lowered."""
        s = self.s
        low = s.context.software_budget
        found = software_renderer(name)
        if low is None or found is None or s.ctx.budget != s.context.budget or low >= s.ctx.budget:
            return False
        s.ctx.budget = low
        with s.quiet():
            self.budget_num.value = low  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
        self.renderer_md.content = (
            f"_This browser draws 3D in software ({html.escape(found)}, no GPU): the display "
            f"budget is {low:,} points per cloud so the next scan shows fast. Raise it here for more detail._"
        )
        if s.scan_id is not None:  # also when its first draw is under way (the latest request wins)
            s.request_update("display")
        return True

    def reset_camera(self) -> None:
        """Put this browser's camera back to the default view."""
        client = self.s.client
        if client is None:
            return
        cam = client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        cam.position = CAMERA_POSITION
        cam.look_at = CAMERA_LOOK_AT


__all__ = ["CAMERA_LOOK_AT", "CAMERA_POSITION", "COLOR_MODES", "LayersTab"]
