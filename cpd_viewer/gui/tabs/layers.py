"""The Layers tab: stage layers on / off with a legend, colour mode, display budget, point size."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import viser

from cpd_viewer.gui import panels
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
