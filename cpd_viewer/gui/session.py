"""One browser's state and controls: its scan, camera, layers, sliders, labelling and tools.

A ``Session`` is built on a ``GuiApi``/``SceneApi`` pair: a client's (each browser its own) or
the server's (a shared view, and what headless tests drive by setting ``handle.value``, where
callbacks get ``event.client is None``). Callbacks never use ``event.client``: the session they
belong to is bound when they are registered.

The session only draws results and sends intents: pipeline runs go to its latest-request-wins
worker, writes go to the workspace store, retraining to the app's single training job.
"""

from __future__ import annotations

import contextlib
import getpass
import logging
import threading
import time
import warnings
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
import viser.transforms as vtf
import viser.uplot as vup

from cpd_viewer.config import PipelineConfig, config_hash
from cpd_viewer.errors import CpdError
from cpd_viewer.gui import panels
from cpd_viewer.gui.draw import LAYERS, DrawContext, clear, clear_layer, draw, draw_arch_gap, world_from_scan
from cpd_viewer.gui.picking import distance_mm, nearest_to_ray, point_to_plane_mm, ray_to_frame
from cpd_viewer.gui.worker import LatestWorker, Ticket
from cpd_viewer.pipeline import STAGES
from cpd_viewer.store import ANGLES_DEG, ScanFilter, ScanRow
from cpd_viewer.workspace import FEATURE_SET_INFO

if TYPE_CHECKING:
    from cpd_viewer.gui.app import ViewerApp
    from cpd_viewer.gui.training import TrainingState
    from cpd_viewer.pipeline import PipelineResult
    from cpd_viewer.scan import Scan

log = logging.getLogger(__name__)
# A tab closed while its worker was drawing: viser warns that the messages go nowhere. Expected; quiet.
warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection", category=UserWarning)

FILTERS: dict[str, str] = {
    "All scans": "all",
    "Unlabelled": "unlabelled",
    "Labelled": "labelled",
    "Next most useful (queue)": "queue",
    "Most uncertain first": "uncertain",
    "Model and label disagree": "disagree",
    "A stage failed": "stage_failed",
    "Flagged (unsure / bad)": "flagged",
}
STATE_OPTIONS = ("any state", *(f"{a}°" for a in ANGLES_DEG))
PICK_MODES = ("Off", "Point coordinates", "Distance (2 points)", "Point to bolt-top plane")
COLOR_MODES = {"Layer colours": "layer", "Rod by surface variation": "variation", "Centerline by plane distance": "distance"}
HOTKEYS = (
    "Hotkeys (click the 3D view first): **0-6** label 0°…270° · **N** next · **B** previous · "
    "**M** next most useful · **Z** undo · **U** toggle unsure · **T** toggle tighten/loosen · Ctrl+K palette"
)
CAMERA_POSITION = (70.0, -250.0, 280.0)
CAMERA_LOOK_AT = (0.0, 10.0, 0.0)
ANNOTATOR_KEY = "cpd_viewer.annotator"
MAX_OPTIONS = 400
"""Scans listed in the scan dropdown (a window around the current one)."""


class Session:
    """Per-browser state and GUI. ``client`` is None for a server-wide (shared or test) session."""

    def __init__(self, app: ViewerApp, client: viser.ClientHandle | None) -> None:
        self.app = app
        self.ws = app.ws
        self.client = client
        self.gui: viser.GuiApi = client.gui if client is not None else app.server.gui
        self.scene: viser.SceneApi = client.scene if client is not None else app.server.scene
        self.id = client.client_id if client is not None else -1
        self._lock = threading.RLock()
        self.cfg: PipelineConfig = self.ws.cfg
        self.scan_id: int | None = None
        self.row: ScanRow | None = None
        self.scan: Scan | None = None
        self.loaded_id: int | None = None
        self.result: PipelineResult | None = None
        self.suggestion: Any = None  # workspace.Suggestion | None
        self.revealed = False
        self.undo_stack: list[tuple[str, int, int | str]] = []
        self.filter_ids: list[int] = []
        self.option_ids: dict[str, int] = {}
        self.picks: list[np.ndarray] = []
        self.last_update_ms: float | None = None
        self.last_timing: dict[str, float] = {}
        self.updates = 0
        self.closed = False
        self._suppress = False  # set while the code (not the user) changes widget values
        self.worker = LatestWorker(f"cpd-session-{self.id}", on_error=self._worker_error)
        self.T_world_scan = world_from_scan(self.ws.template.nominal_T_scan_template)
        self.ctx = DrawContext(self.scene, budget=app.budget)
        self.layer_visible = {layer.key: layer.visible for layer in LAYERS}
        self._gap_job: threading.Thread | None = None
        self.arch_gap_mm: float | None = None
        """The arch gap of the shown result (mm) while the arch-gap layer is on."""
        self._build_scene()
        self._build_gui()
        self._build_commands()
        self.refresh_browser()
        self.refresh_models()
        self.show_training(app.training.state)
        first = self.ws.next_useful() or (self.filter_ids[0] if self.filter_ids else None)
        if first is not None:
            self.go_to(first)
        else:
            self.info_md.content = ("**No scans in this workspace yet.** Upload one (side panel, Tools tab) or run "
                                    f"`cpd-viewer import {self.ws.root} SCANS...`.")

    # -- construction ----------------------------------------------------------------------
    def _build_scene(self) -> None:
        se3 = vtf.SE3.from_matrix(self.T_world_scan)
        self.scene.set_up_direction("+z")
        self.scene.add_grid("/grid", width=400.0, height=400.0, cell_size=10.0, section_size=50.0,
                            position=(0.0, 0.0, -28.0), cell_color=(220, 220, 220), section_color=(170, 170, 170))
        self.scene.add_frame("/scan", show_axes=False, wxyz=se3.rotation().wxyz, position=se3.translation())
        self.layer_nodes = {}
        for layer in LAYERS:
            self.layer_nodes[layer.key] = self.scene.add_frame(f"/scan/{layer.key}", show_axes=False, visible=layer.visible)
        self.scene.on_click()(self._on_scene_click)
        if self.client is not None:
            cam = self.client.camera
            with contextlib.suppress(Exception):
                cam.near, cam.far = 1.0, 5000.0
                cam.up_direction = (0.0, 0.0, 1.0)
                cam.position = CAMERA_POSITION
                cam.look_at = CAMERA_LOOK_AT

    def _build_gui(self) -> None:
        g = self.gui
        # Top: where am I, how far along.
        self.info_md = g.add_markdown("_Loading…_")
        self.counts_md = g.add_markdown("")
        with g.add_folder("Scans"):
            self.filter_dd = g.add_dropdown("Filter", tuple(FILTERS), initial_value="All scans")
            self.state_dd = g.add_dropdown("State", STATE_OPTIONS, initial_value="any state")
            self.scan_dd = g.add_dropdown("Scan", ("(none)",), initial_value="(none)")
            self.nav = g.add_button_group("Go", ("◀ Previous", "Next ▶", "Most useful"))
            self.jump_text = g.add_text("Jump to (id or name)", "")
            self.jump_btn = g.add_button("Jump", icon=viser.Icon.SEARCH, color="gray")
        self.filter_dd.on_update(lambda e: self._user(self.refresh_browser))
        self.state_dd.on_update(lambda e: self._user(self.refresh_browser))
        self.scan_dd.on_update(lambda e: self._user(self._scan_chosen))
        self.nav.on_click(lambda e: self._nav(self.nav.value))
        self.jump_btn.on_click(lambda e: self.jump(self.jump_text.value))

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
            self.annotator_text = g.add_text("Annotator", self.app.annotator or _default_annotator())
        with g.add_folder("History", expand_by_default=True):
            self.history_md = g.add_markdown("")
        g.add_markdown(HOTKEYS)
        self.angle_group.on_click(lambda e: self.label(int(self.angle_group.value)))
        self.undo_btn.on_click(lambda e: self.undo())
        self.bad_btn.on_click(lambda e: self.flag_bad(self.bad_reason.value))
        self.clear_btn.on_click(lambda e: self.clear_flags())
        self.blind_cb.on_update(lambda e: self._user(self.refresh_suggestion))
        self.annotator_text.on_update(lambda e: self._user(self._remember_annotator))
        if self.client is not None and self.app.annotator is None:
            threading.Thread(target=self._recall_annotator, name="cpd-annotator", daemon=True).start()

        # The stage inspector: a second panel, docked on the left.
        self.side = g.add_panel()
        tabs = self.side
        with tabs.add_tab("Layers", viser.Icon.STACK_2):
            self.legend_html = g.add_html(panels.legend_html(self.layer_visible, {}))
            self.layer_cbs: dict[str, Any] = {}
            with g.add_folder("Show layers", expand_by_default=True):
                for layer in LAYERS:
                    cb = g.add_checkbox(layer.label, layer.visible, hint=layer.description)
                    cb.on_update(lambda e, k=layer.key: self._user(self.set_layer, k))
                    self.layer_cbs[layer.key] = cb
            self.color_dd = g.add_dropdown("Colour by", tuple(COLOR_MODES), initial_value="Layer colours")
            self.budget_num = g.add_number("Display budget (points)", self.app.budget, min=1000, max=5_000_000, step=1000)
            self.exact_cb = g.add_checkbox("Exact (send every point)", False)
            self.size_sl = g.add_slider("Point size (mm)", 0.1, 3.0, 0.1, 0.5)
            self.camera_btn = g.add_button("Reset camera", icon=viser.Icon.CAMERA)
        self.color_dd.on_update(lambda e: self._user(self._display_changed))
        self.budget_num.on_update(lambda e: self._user(self._display_changed))
        self.exact_cb.on_update(lambda e: self._user(self._display_changed))
        self.size_sl.on_update(lambda e: self._user(self._display_changed))
        self.camera_btn.on_click(lambda e: self.reset_camera())

        with tabs.add_tab("Pipeline", viser.Icon.ADJUSTMENTS):
            c = self.cfg
            self.k_slider = g.add_slider("k (normals)", 3, 64, 1, c.normals.k)
            self.p_slider = g.add_slider("p (features)", 100, 10_000, 100, c.features.p)
            with g.add_folder("Advanced", expand_by_default=False):
                self.voxel_num = g.add_number("Rod voxel (mm)", c.crop.voxel_size_mm, min=0.0, max=5.0, step=0.05)
                self.reg_method_dd = g.add_dropdown(
                    "Registration", ("features", "icp"), initial_value=c.registration.method,
                    hint="features: bolt axis + plate plane + plate outline (default); icp: yaw seeds + point-to-point ICP")
                self.scan_voxel_num = g.add_number("ICP scan voxel (mm)", c.registration.scan_voxel_mm, min=0.2, max=10.0, step=0.1,
                                                   hint="icp method: the scan is thinned to this voxel")
                rr = c.centerline.rod_radius_mm or self.ws.template.rod_radius_mm
                self.radius_num = g.add_number("Rod radius (mm)", rr, min=1.0, max=20.0, step=0.1)
                self.icp_dist_num = g.add_number("ICP distance (mm)", c.registration.max_correspondence_mm, min=0.1, max=20.0, step=0.1,
                                                 hint="fitness / RMSE correspondence distance; icp method: the final ICP stage's")
                self.icp_iter_num = g.add_number("ICP iterations", c.registration.max_iterations, min=1, max=500, step=1,
                                                 hint="icp method: iterations of each ICP stage")
                self.msac_num = g.add_number("MSAC threshold (mm)", c.plane.threshold_mm, min=0.01, max=5.0, step=0.01)
                self.reset_cfg_btn = g.add_button("Reset to workspace config", icon=viser.Icon.REFRESH)
                self.apply_cfg_btn = g.add_button("Make this the workspace config", color="orange", icon=viser.Icon.DEVICE_FLOPPY,
                                                  hint="Features, training and suggestions then use it (features are recomputed)")
            self.status_md = g.add_markdown("")
            self.profile_plot = g.add_uplot(
                data=(np.zeros(2), np.zeros(2)),
                series=(vup.Series(label="rank"), vup.Series(label="distance (mm)", stroke="#9428bd", width=2)),
                scales={"x": vup.Scale(time=False), "y": vup.Scale(auto=True)},
                title="Sorted projection distances (features)", aspect=1.6,
            )
            with g.add_folder("Diagnostics", expand_by_default=True):
                self.diag_md = g.add_markdown(panels.diagnostics_markdown(None))
                self.stage_dd = g.add_dropdown("Stage details", STAGES, initial_value="registration")
                self.stage_md = g.add_markdown("")
        self.stage_dd.on_update(lambda e: self._user(self._show_stage))
        for h in (self.k_slider, self.p_slider, self.voxel_num, self.reg_method_dd, self.scan_voxel_num, self.radius_num, self.icp_dist_num,
                  self.icp_iter_num, self.msac_num):
            h.on_update(lambda e: self._user(self._params_changed))
        self.reset_cfg_btn.on_click(lambda e: self.reset_config())
        self.apply_cfg_btn.on_click(lambda e: self.apply_config())

        with tabs.add_tab("Model", viser.Icon.BRAIN):
            self.features_dd = g.add_dropdown("Feature set", tuple(FEATURE_SET_INFO), initial_value=self.ws.model_features,
                                              hint="what the model is trained on and predicts from (shared by every browser)")
            self.features_md = g.add_markdown(panels.feature_set_markdown(self.ws.model_features))
            self.model_md = g.add_markdown(panels.model_markdown(None))
            self.retrain_btn = g.add_button("Retrain", color="green", icon=viser.Icon.PLAYER_PLAY)
            self.train_md = g.add_markdown("")
            self.train_bar = g.add_progress_bar(0.0, animated=False)
            self.loss_plot = g.add_uplot(
                data=(np.array([0.0, 1.0]), np.zeros(2), np.zeros(2)),
                series=(vup.Series(label="epoch"), vup.Series(label="train RMSE °", stroke="#1f77b4", width=2),
                        vup.Series(label="val RMSE °", stroke="#d62728", width=2)),
                scales={"x": vup.Scale(time=False), "y": vup.Scale(auto=True)},
                title="Training loss (RMSE, degrees)", aspect=1.6, visible=False,
            )
            self.parity = None  # plotly, created on the first result (plotly.js is ~3 MB)
            self.parity_slot = g.add_folder("Parity plot (cross-validated)", expand_by_default=True)
            with self.parity_slot:
                self.parity_md = g.add_markdown("_Retrain, or pick a model version below and show its parity plot._")
            self.gap_plot = None  # plotly, created on demand
            self.gap_slot = g.add_folder("Arch gap vs label (calibration)", expand_by_default=False)
            with self.gap_slot:
                self.gap_md = g.add_markdown("_The gap-plus input of every labelled scan against its label, per fastener._")
                self.gap_btn = g.add_button("Show arch gap vs label", icon=viser.Icon.CHART_DOTS, color="gray")
            self.model_dd = g.add_dropdown("Model version", ("(none)",), initial_value="(none)")
            self.use_model_btn = g.add_button("Use this model for suggestions", icon=viser.Icon.CHECK)
            self.parity_btn = g.add_button("Show its parity plot", icon=viser.Icon.CHART_DOTS, color="gray")
        self.features_dd.on_update(lambda e: self._user(self.set_feature_set, self.features_dd.value))
        self.gap_btn.on_click(lambda e: self.show_gap_calibration())
        self.retrain_btn.on_click(lambda e: self.retrain())
        self.parity_btn.on_click(lambda e: self.show_parity(self.model_dd.value))
        self.use_model_btn.on_click(lambda e: self.use_model(self.model_dd.value))

        with tabs.add_tab("Tools", viser.Icon.TOOL):
            self.pick_dd = g.add_dropdown("Click mode", PICK_MODES, initial_value="Off")
            self.pick_md = g.add_markdown("_Choose a click mode, then click a point in the 3D view._")
            self.clear_picks_btn = g.add_button("Clear measurements")
            g.add_divider()
            self.shot_btn = g.add_button("Screenshot (PNG)", icon=viser.Icon.PHOTO)
            self.csv_btn = g.add_button("Export labels + features (CSV)", icon=viser.Icon.TABLE_EXPORT)
            self.viser_btn = g.add_button("Export scene (.viser)", icon=viser.Icon.FILE_EXPORT)
            self.html_btn = g.add_button("Export scene (HTML)", icon=viser.Icon.WORLD_WWW)
            g.add_divider()
            self.upload_btn = g.add_upload_button("Upload scan", icon=viser.Icon.UPLOAD, hint="PLY, PCD, XYZ, NPY, LAS…")
        self.pick_dd.on_update(lambda e: self._user(self.clear_picks))
        self.clear_picks_btn.on_click(lambda e: self.clear_picks())
        self.shot_btn.on_click(lambda e: self.screenshot())
        self.csv_btn.on_click(lambda e: self.export_csv())
        self.viser_btn.on_click(lambda e: self.export_scene("viser"))
        self.html_btn.on_click(lambda e: self.export_scene("html"))
        self.upload_btn.on_upload(lambda e: self.upload(self.upload_btn.value.name, self.upload_btn.value.content))

        with contextlib.suppress(Exception):  # placement is cosmetic
            g.main_panel.dock_right()
            g.main_panel.set_width(400)
            self.side.dock_left()
            self.side.set_width(400)

    def _build_commands(self) -> None:
        g = self.gui
        self.commands = []
        for i, a in enumerate(ANGLES_DEG):
            c = g.add_command(f"Label {a}°", hotkey=str(i), description=f"state {i + 1}")  # type: ignore[arg-type]
            c.on_trigger(lambda e, a=a: self.label(a))
            self.commands.append(c)
        for label, key, fn in (
            ("Next scan", "N", lambda e: self.next()),
            ("Previous scan", "B", lambda e: self.previous()),
            ("Next most useful scan", "M", lambda e: self.next_useful()),
            ("Undo last action", "Z", lambda e: self.undo()),
            ("Toggle unsure", "U", lambda e: self._toggle(self.unsure_cb)),
            ("Toggle tighten / loosen", "T", lambda e: self._toggle_direction()),
        ):
            c = g.add_command(label, hotkey=key)  # type: ignore[arg-type]
            c.on_trigger(fn)
            self.commands.append(c)

    def close(self) -> None:
        self.closed = True
        self.worker.close(timeout=2.0)

    # -- small helpers ---------------------------------------------------------------------
    def _user(self, fn, *args) -> None:
        """Run a widget callback unless the change came from this code."""
        if not self._suppress:
            fn(*args)

    @contextlib.contextmanager
    def _quiet(self):
        prev, self._suppress = self._suppress, True
        try:
            yield
        finally:
            self._suppress = prev

    def _toggle(self, cb) -> None:
        cb.value = not cb.value

    def _toggle_direction(self) -> None:
        self.direction_dd.value = "loosen" if self.direction_dd.value == "tighten" else "tighten"

    def _recall_annotator(self) -> None:
        """The annotator name this browser used last time (browser localStorage)."""
        try:
            name = self.client.local_storage.get_item(ANNOTATOR_KEY, timeout=5.0)  # type: ignore[union-attr]
        except Exception:  # noqa: BLE001 - storage blocked, tab gone, old browser
            return
        if name and not self.closed:
            with self._quiet():
                self.annotator_text.value = name

    def _remember_annotator(self) -> None:
        if self.client is not None:
            with contextlib.suppress(Exception):
                self.client.local_storage.set_item(ANNOTATOR_KEY, self.annotator)

    @property
    def annotator(self) -> str:
        return (self.annotator_text.value or "").strip() or _default_annotator()

    @property
    def cfg_hash(self) -> str:
        return config_hash(self.cfg)

    def notify(self, title: str, body: str, *, color: str | None = None, auto_close: float | None = 6.0) -> None:
        """A notification in this browser (every browser for the server-wide session)."""
        self.app.notify(title, body, color=color, session=self, auto_close=auto_close)

    def _worker_error(self, err: BaseException) -> None:
        if self.closed:
            return
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        self.status_md.content = f"✗ **Pipeline error:** {msg}"
        self.notify("Pipeline error", msg, color="red")

    # -- scan browser ----------------------------------------------------------------------
    def _filter(self) -> ScanFilter:
        name = FILTERS.get(self.filter_dd.value, "all")
        kw: dict[str, Any] = {}
        if name == "stage_failed":
            kw["config_hash"] = self.ws.config_hash
        st = self.state_dd.value
        if st != "any state":
            kw["state_deg"] = int(st.rstrip("°"))
            if name in ("unlabelled", "queue"):
                name = "all"  # a state filter implies labelled scans
        return ScanFilter.preset(name, **kw)

    def refresh_browser(self) -> None:
        """Re-query the filtered list, the dropdown and the counts (after any write, any browser)."""
        with self._lock:
            rows = self.ws.store.list_scans(self._filter())
            self.filter_ids = [r.scan.id for r in rows]
            pos = self.filter_ids.index(self.scan_id) if self.scan_id in self.filter_ids else 0
            lo = max(0, min(pos - MAX_OPTIONS // 2, len(rows) - MAX_OPTIONS))
            window = rows[lo : lo + MAX_OPTIONS]
            titles = [panels.scan_title(r) for r in window]
            self.option_ids = dict(zip(titles, (r.scan.id for r in window)))
            current = next((t for t, i in self.option_ids.items() if i == self.scan_id), None)
            with self._quiet():
                if titles:
                    self.scan_dd.options = tuple(titles) if current else ("(not in this filter)", *titles)
                    self.scan_dd.value = current or "(not in this filter)"
                else:
                    self.scan_dd.options = ("(no scans)",)
                    self.scan_dd.value = "(no scans)"
            self.refresh_counts()
            if self.scan_id is not None:
                self.row = next((r for r in rows if r.scan.id == self.scan_id), None) or self._row(self.scan_id)
                self.refresh_scan_panels()

    def refresh_counts(self) -> None:
        c = self.ws.store.counts(config_hash=self.ws.config_hash)
        n = len(self.filter_ids)
        i = self.filter_ids.index(self.scan_id) + 1 if self.scan_id in self.filter_ids else 0
        self.counts_md.content = panels.counts_markdown(c, position=(i, n), filter_name=self.filter_dd.value)

    def _row(self, scan_id: int) -> ScanRow | None:
        return self.ws.store.scan_row(scan_id, config_hash=self.ws.config_hash)

    def _scan_chosen(self) -> None:
        sid = self.option_ids.get(self.scan_dd.value)
        if sid is not None and sid != self.scan_id:
            self.go_to(sid)

    def _nav(self, which: str) -> None:
        if which.startswith("◀"):
            self.previous()
        elif which.startswith("Next"):
            self.next()
        else:
            self.next_useful()

    def _neighbour(self, step: int) -> int | None:
        ids = self.filter_ids
        if not ids:
            return None
        if self.scan_id in ids:
            j = ids.index(self.scan_id) + step
            return ids[j] if 0 <= j < len(ids) else None
        # Current scan left the filter (e.g. just labelled in 'Unlabelled'): the nearest by id.
        after = [i for i in ids if (i > (self.scan_id or -1)) == (step > 0)]
        if not after:
            return None
        return min(after) if step > 0 else max(after)

    def next(self) -> None:
        sid = self._neighbour(+1)
        if sid is None:
            self.notify("End of list", f"No next scan in '{self.filter_dd.value}'.", auto_close=3)
            return
        self.go_to(sid)

    def previous(self) -> None:
        sid = self._neighbour(-1)
        if sid is None:
            self.notify("Start of list", f"No previous scan in '{self.filter_dd.value}'.", auto_close=3)
            return
        self.go_to(sid)

    def next_useful(self) -> None:
        sid = self.ws.next_useful(exclude={self.scan_id} if self.scan_id is not None else ())
        if sid is None:
            self.notify("Queue empty", "Every scan is labelled (or flagged bad).", color="green", auto_close=4)
            return
        self.go_to(sid)

    def jump(self, text: str) -> None:
        t = (text or "").strip().lstrip("#")
        if not t:
            return
        sid = None
        if t.isdigit() and self.ws.store.get_scan(int(t)) is not None:
            sid = int(t)
        else:
            rows = self.ws.store.list_scans(ScanFilter(path_contains=t), limit=1)
            sid = rows[0].scan.id if rows else None
        if sid is None:
            self.notify("Not found", f"No scan with id or name '{t}'.", color="yellow", auto_close=4)
            return
        self.go_to(sid)

    def go_to(self, scan_id: int) -> None:
        """Show a scan: panels now, cloud and pipeline in the worker."""
        with self._lock:
            if self.scan_id != scan_id:
                self.revealed = False
                self.picks = []
            self.scan_id = scan_id
            self.row = self._row(scan_id)
        self.refresh_browser()
        self.refresh_suggestion()
        self.request_update("scan")

    # -- per-scan panels -------------------------------------------------------------------
    def refresh_scan_panels(self) -> None:
        sid = self.scan_id
        if sid is None:
            return
        scan = self.scan if self.loaded_id == sid else None
        units = None
        if scan is not None:
            units = scan.units_in_file + (" (auto-detected)" if scan.units_reason.startswith("auto") else "")
        info = panels.scan_info_markdown(self.row, None if scan is None else scan.n_points, units)
        if self.app.template_changed:
            info = ("⚠ **The fastener template changed since this workspace was made**: cached features and "
                    "models may be stale (re-extract, retrain).\n\n") + info
        self.info_md.content = info
        self.history_md.content = panels.history_markdown(self.ws.store.label_history(sid), self.ws.store.flag_history(sid))

    def refresh_suggestion(self) -> None:
        sid = self.scan_id
        rec = self.ws.active_model()
        if sid is None:
            self.suggestion = None
            self.suggest_md.content = panels.suggestion_markdown(None, None, None, hidden=False)
            return
        feats = None  # None: the cached vector of the model's feature set
        r = self.result
        if (self.ws.model_features == "cpd" and r is not None and r.ok and self.loaded_id == sid
                and r.config_hash == self.ws.config_hash):
            feats = r.feature_vector
        try:
            self.suggestion = self.ws.suggestion(sid, feats)
        except (CpdError, ValueError) as err:
            log.warning("suggestion failed: %s", err)
            self.suggestion = None
        s = self.suggestion
        hidden = bool(self.blind_cb.value) and not self.revealed
        self.suggest_md.content = panels.suggestion_markdown(
            None if s is None else s.angle_deg, None if s is None else s.std_deg,
            None if rec is None else rec.version, hidden=hidden,
            reason="features not computed yet" if s is None and rec is not None else "",
        )

    # -- pipeline --------------------------------------------------------------------------
    def _config_from_widgets(self) -> PipelineConfig:
        c = self.cfg
        rr = float(self.radius_num.value)
        tpl_r = self.ws.template.rod_radius_mm
        return replace(
            c,
            normals=replace(c.normals, k=int(self.k_slider.value)),
            features=replace(c.features, p=int(self.p_slider.value)),
            crop=replace(c.crop, voxel_size_mm=float(self.voxel_num.value)),
            registration=replace(c.registration, method=str(self.reg_method_dd.value),
                                 scan_voxel_mm=float(self.scan_voxel_num.value),
                                 max_correspondence_mm=float(self.icp_dist_num.value),
                                 max_iterations=int(self.icp_iter_num.value)),
            centerline=replace(c.centerline, rod_radius_mm=None if abs(rr - tpl_r) < 1e-9 else rr),
            plane=replace(c.plane, threshold_mm=float(self.msac_num.value)),
        )

    def _params_changed(self) -> None:
        try:
            cfg = self._config_from_widgets()
        except ValueError as err:  # __post_init__ refused a value
            self.notify("Invalid parameter", str(err), color="yellow")
            return
        self.cfg = cfg
        self.request_update("params")

    def set_config(self, cfg: PipelineConfig) -> None:
        """Set every parameter widget from ``cfg`` and re-run."""
        self.cfg = cfg
        with self._quiet():
            self.k_slider.value = cfg.normals.k
            self.p_slider.value = cfg.features.p
            self.voxel_num.value = cfg.crop.voxel_size_mm
            self.reg_method_dd.value = cfg.registration.method
            self.scan_voxel_num.value = cfg.registration.scan_voxel_mm
            self.radius_num.value = cfg.centerline.rod_radius_mm or self.ws.template.rod_radius_mm
            self.icp_dist_num.value = cfg.registration.max_correspondence_mm
            self.icp_iter_num.value = cfg.registration.max_iterations
            self.msac_num.value = cfg.plane.threshold_mm
        self.request_update("params")

    def reset_config(self) -> None:
        self.set_config(self.ws.cfg)

    def apply_config(self) -> None:
        if self.cfg_hash == self.ws.config_hash:
            self.notify("Workspace config", "This already is the workspace config.", auto_close=3)
            return
        self.ws.set_config(self.cfg)
        self.app.config_changed()
        self.notify("Workspace config changed", f"config {self.cfg_hash}: features are recomputed on demand; retrain for "
                    "suggestions under it.", color="orange", auto_close=10)

    def _display_changed(self) -> None:
        self.ctx.budget = int(self.budget_num.value)
        self.ctx.exact = bool(self.exact_cb.value)
        self.ctx.color_mode = COLOR_MODES.get(self.color_dd.value, "layer")
        self.ctx.point_size_mm = float(self.size_sl.value)
        self.request_update("display")

    def request_update(self, reason: str) -> Ticket | None:
        """Ask the worker to (load and) run the pipeline for the current scan and config."""
        if self.scan_id is None or self.closed:
            return None
        self.status_md.content = "… running"
        return self.worker.submit(self._job, self.scan_id, self.cfg, reason, time.perf_counter())

    def _job(self, ticket: Ticket, scan_id: int, cfg: PipelineConfig, reason: str, t_request: float) -> None:
        from cpd_viewer.pipeline import run_pipeline

        t0 = time.perf_counter()
        new_scan = self.loaded_id != scan_id
        if new_scan:
            scan = self.ws.load_scan(scan_id)
            if ticket.stale or self.closed:
                return
            with self.app.server.atomic() if self.client is None else self.client.atomic():
                clear(self.ctx)
                for n in ("/scan/picks/m", "/scan/picks/lines"):
                    with contextlib.suppress(Exception):
                        self.scene.remove_by_name(n)
                draw(scan, self.ctx)
            self.scan, self.loaded_id, self.result = scan, scan_id, None
        elif reason == "display":
            scan = self.scan
            assert scan is not None
            self.ctx.drawn.clear()
            draw(scan, self.ctx)
        scan = self.scan
        assert scan is not None
        t_load = time.perf_counter()
        res = run_pipeline(scan, self.ws.template, cfg, previous=self.result)
        t_run = time.perf_counter()
        self.result = res  # newer jobs reuse its stages even if we do not draw it
        if ticket.stale or self.closed:
            return
        gap_desc = self._arch_gap(res) if self.layer_visible.get("gap") else None
        with self.app.server.atomic() if self.client is None else self.client.atomic():
            draw(res, self.ctx)
            self._draw_profile(res)
            if gap_desc is not None:
                draw_arch_gap(gap_desc, res, (self.ws.template.midpoint_gap or {}).get("block_top_box"), self.ctx)
            else:
                clear_layer(self.ctx, "gap")
        t_draw = time.perf_counter()
        self.last_update_ms = (t_draw - t_request) * 1e3
        self.last_timing = {"load_ms": (t_load - t0) * 1e3, "pipeline_ms": (t_run - t_load) * 1e3,
                            "draw_ms": (t_draw - t_run) * 1e3, "total_ms": self.last_update_ms}
        self.updates += 1
        self.diag_md.content = panels.diagnostics_markdown(res)
        self._show_stage()
        self.status_md.content = (
            f"{'✓' if res.ok else '✗'} updated in **{self.last_update_ms:.0f} ms** (pipeline {self.last_timing['pipeline_ms']:.0f}, "
            f"draw {self.last_timing['draw_ms']:.0f}; reused: {', '.join(res.reused) or 'none'})"
            + (f" · arch gap **{self.arch_gap_mm:.3f} mm**" if gap_desc is not None and self.arch_gap_mm is not None else "")
        )
        self.legend_html.content = panels.legend_html(self.layer_visible, self.ctx.counts)
        if new_scan:
            self.refresh_scan_panels()
        # Feed the cache when looking at the workspace config (the features are then free).
        if res.config_hash == self.ws.config_hash:
            try:
                if not self.ws.has_features(scan_id):
                    self.ws.record_result(scan_id, res)
            except CpdError as err:
                log.warning("cannot cache features: %s", err)
            if new_scan or self.suggestion is None:
                self.refresh_suggestion()

    def _show_stage(self) -> None:
        self.stage_md.content = panels.stage_details_markdown(self.result, self.stage_dd.value)

    def _draw_profile(self, res: PipelineResult) -> None:
        f = res.features
        if f is None or len(f.features) < 2:
            self.profile_plot.data = (np.array([0.0, 1.0]), np.zeros(2))
            return
        x = np.arange(len(f.features), dtype=np.float64)
        self.profile_plot.data = (x, f.features.astype(np.float64))

    def _arch_gap(self, res: PipelineResult):
        """The gap-plus descriptors of ``res`` (``compute_descriptors`` reuses them for the same
        result; None when not measurable)."""
        if not res.ok:
            self.arch_gap_mm = None
            return None
        from cpd_viewer.descriptors import compute_descriptors

        try:
            desc = compute_descriptors(res, self.ws.template)
        except (ValueError, np.linalg.LinAlgError) as err:
            log.warning("arch gap: %s", err)
            desc = None
        g = None if desc is None else desc.gap.gap_mm
        self.arch_gap_mm = float(g) if g is not None and np.isfinite(g) else None
        return desc

    def wait_idle(self, timeout: float = 30.0) -> bool:
        return self.worker.wait_idle(timeout)

    # -- layers ----------------------------------------------------------------------------
    def set_layer(self, key: str, on: bool | None = None) -> None:
        if on is None:
            on = bool(self.layer_cbs[key].value)
        else:
            with self._quiet():
                self.layer_cbs[key].value = on
        self.layer_visible[key] = on
        self.layer_nodes[key].visible = on
        if key == "gap" and on:  # computed on demand: every stage is reused, only the measurement runs
            self.request_update("gap")
        self.legend_html.content = panels.legend_html(self.layer_visible, self.ctx.counts)

    def reset_camera(self) -> None:
        if self.client is None:
            return
        cam = self.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        cam.position = CAMERA_POSITION
        cam.look_at = CAMERA_LOOK_AT

    # -- labelling -------------------------------------------------------------------------
    def label(self, angle_deg: int) -> int | None:
        """Record a label for the current scan (button, hotkey); returns the event id."""
        with self._lock:
            sid = self.scan_id
            if sid is None:
                self.notify("No scan", "Select a scan first.", color="yellow", auto_close=3)
                return None
            nxt = self._next_after_label(sid)
            s = self.suggestion
            blind = bool(self.blind_cb.value) and not self.revealed and s is not None
            note = (self.note_text.value or "").strip() or None
            try:
                ev = self.ws.store.add_label(
                    sid, int(angle_deg), self.direction_dd.value, self.annotator, self.cfg_hash,
                    model_version=None if s is None else s.model_version,
                    suggestion_deg=None if s is None else s.angle_deg,
                    suggestion_std_deg=None if s is None else s.std_deg,
                    blind=blind, note=note,
                )
                self.undo_stack.append(("label", sid, ev))
                if self.unsure_cb.value:
                    self.ws.store.add_flag(sid, "unsure", self.annotator, note)
                    self.undo_stack.append(("flag", sid, "unsure"))
            except (CpdError, ValueError) as err:
                self.notify("Label not saved", str(err), color="red")
                return None
            self.revealed = True
            with self._quiet():
                self.note_text.value = ""
                self.unsure_cb.value = False
        self.app.labels_changed(self)
        msg = f"#{sid}: {angle_deg}° {self.direction_dd.value}"
        if s is not None and blind:
            msg += f" (model said {s.angle_deg:.0f}° ± {s.std_deg or 0:.0f}°)"
        self.notify("Labelled", msg, color="green", auto_close=2)
        if self.auto_cb.value and nxt is not None:
            self.go_to(nxt)
        else:
            self.refresh_suggestion()
        return ev

    def _next_after_label(self, sid: int) -> int | None:
        if FILTERS.get(self.filter_dd.value) == "queue":
            return self.ws.next_useful(exclude={sid})
        ids = self.filter_ids
        if sid in ids:
            j = ids.index(sid)
            return ids[j + 1] if j + 1 < len(ids) else None
        return self._neighbour(+1)

    def undo(self) -> None:
        """Undo this browser's last label or flag (walks back; another browser's work is safe)."""
        with self._lock:
            if not self.undo_stack:
                self.notify("Nothing to undo", "No label or flag from this browser yet.", auto_close=3)
                return
            kind, sid, what = self.undo_stack.pop()
            if kind == "label":
                done = self.ws.store.undo_label(sid, self.annotator, expected_event_id=int(what))
                if done is None:
                    self.notify("Not undone", f"Scan #{sid} was relabelled meanwhile (by another browser?).", color="yellow")
                else:
                    self.notify("Undone", f"#{sid}: label {done.angle_deg}° {done.direction} retracted", auto_close=3)
            else:
                self.ws.store.add_flag(sid, "clear", self.annotator, "undo", clears=str(what))
                self.notify("Undone", f"#{sid}: flag {what} cleared", auto_close=3)
        self.app.labels_changed(self)
        if sid != self.scan_id:
            self.go_to(sid)
        else:
            self.refresh_suggestion()

    def flag_bad(self, reason: str) -> None:
        sid = self.scan_id
        if sid is None:
            return
        reason = (reason or "").strip() or "no reason given"
        self.ws.store.add_flag(sid, "bad_scan", self.annotator, reason)
        self.undo_stack.append(("flag", sid, "bad_scan"))
        with self._quiet():
            self.bad_reason.value = ""
        self.app.labels_changed(self)
        self.notify("Flagged", f"#{sid} flagged bad scan: {reason}", color="orange", auto_close=3)

    def clear_flags(self) -> None:
        sid = self.scan_id
        if sid is None:
            return
        self.ws.store.add_flag(sid, "clear", self.annotator)
        self.app.labels_changed(self)

    # -- models ----------------------------------------------------------------------------
    def retrain(self) -> None:
        if not self.app.training.start(self):
            self.notify("Training running", "One retrain at a time: wait for it to finish.", auto_close=3)

    def show_training(self, st: TrainingState) -> None:
        running = st.running
        self.retrain_btn.disabled = running
        self.retrain_btn.label = "Training…" if running else "Retrain"
        self.train_bar.value = 100.0 * st.fraction
        self.train_bar.animated = running
        self.train_md.content = (f"**{st.message}**" if st.message else "") + (f" — {st.curve_label}" if running and st.curve_label else "")
        if len(st.epochs) >= 2:
            self.loss_plot.visible = True
            self.loss_plot.data = (np.asarray(st.epochs), np.asarray(st.train_rmse), np.asarray(st.val_rmse))
        if not running and st.result is not None:
            r = st.result
            self._show_parity(r.version, r.metrics, r.y_true, r.y_cv, r.scan_ids, r.groups)

    def show_parity(self, option: str) -> None:
        """The parity plot of a registered model (from the CV predictions stored with it)."""
        if not option.startswith("v"):
            return
        rec = self.ws.store.get_model(int(option[1:].split(" ", 1)[0]))
        cvp = (rec.metrics or {}).get("cv_predictions") if rec is not None else None
        if rec is None or not cvp:
            self.parity_md.content = "_No cross-validated predictions stored with this model._"
            return
        y_cv = np.array([np.nan if v is None else v for v in cvp["y_cv"]], float)
        self._show_parity(rec.version, rec.metrics, np.asarray(cvp["y_true"], float), y_cv,
                          np.asarray(cvp["scan_id"]), np.asarray(cvp["group"]))

    def _show_parity(self, version: int, metrics: dict, y_true: np.ndarray, y_cv: np.ndarray, scan_ids: np.ndarray,
                     groups: np.ndarray) -> None:
        import plotly.graph_objects as go

        ok = np.isfinite(y_cv)
        if not ok.any():
            self.parity_md.content = "_No cross-validated predictions (labels from at least 2 fasteners needed)._"
            return
        jitter = (np.random.default_rng(0).random(int(ok.sum())) - 0.5) * 8.0
        fig = go.Figure()
        fig.add_trace(go.Scatter(x=[-20, 290], y=[-20, 290], mode="lines", line=dict(color="#888", dash="dash"), name="ideal"))
        fig.add_trace(go.Scatter(x=[-20, 290], y=[2.5, 312.5], mode="lines", line=dict(color="#ccc", width=1), name="±22.5°",
                                 showlegend=True))
        fig.add_trace(go.Scatter(x=[-20, 290], y=[-42.5, 267.5], mode="lines", line=dict(color="#ccc", width=1), showlegend=False))
        fig.add_trace(go.Scatter(x=y_true[ok] + jitter, y=y_cv[ok], mode="markers", name="CV prediction",
                                 marker=dict(size=6, color="#1f77b4", opacity=0.75),
                                 text=[f"scan #{i} (fastener {g})" for i, g in zip(scan_ids[ok], groups[ok])]))
        cv = metrics.get("cv") or {}
        fig.update_layout(
            title=dict(text=f"v{version}: CV RMSE {cv.get('rmse_deg', float('nan')):.1f}° "
                            f"({cv.get('rmse_states', float('nan')):.2f} states, {cv.get('rmse_mm', float('nan')):.3f} mm)",
                       font=dict(size=12)),
            xaxis=dict(title="label (°)", range=[-30, 300], tickvals=list(ANGLES_DEG)),
            yaxis=dict(title="predicted (°)", range=[-30, 300], tickvals=list(ANGLES_DEG)),
            margin=dict(l=50, r=10, t=40, b=40), height=320, legend=dict(orientation="h", y=-0.25),
        )
        self.parity_md.content = ""
        self.parity = self._put_plot(self.parity, self.parity_slot, fig)

    def _put_plot(self, handle, slot, fig):
        """Show ``fig`` in ``handle`` (a plotly handle), creating it in ``slot`` the first time
        (plotly.js is ~3 MB: sent only when a plot is first wanted)."""
        if handle is None:
            with slot:
                return self.gui.add_plotly(fig, aspect=1.0, config={"displayModeBar": False})
        handle.figure = fig
        return handle

    def show_gap_calibration(self, _from_worker: bool = False) -> None:
        """Scatter of the cached arch gap (gap-plus) of every labelled scan against its label, a line
        per fastener: how well the measurement separates the states across fasteners."""
        import plotly.graph_objects as go

        ws = self.ws
        labelled = ws.store.scan_ids("labelled")
        y, gap, ids = ws.labelled_feature_values("gap-plus")
        missing = len(labelled) - len(y)
        if missing > 0 and ws.model_features == "gap-plus" and not _from_worker:
            if self._gap_job is not None and self._gap_job.is_alive():
                return
            self.gap_md.content = f"_Measuring the arch gap of {missing} labelled scans…_"

            def job() -> None:
                try:
                    ws.compute_features(labelled, progress=lambda d, n: setattr(
                        self.gap_md, "content", f"_Measuring the arch gap: {d} / {n} scans…_"))
                except CpdError as err:
                    self.notify("Arch gap", f"could not measure: {err}", color="red")
                    return
                self.show_gap_calibration(_from_worker=True)

            self._gap_job = threading.Thread(target=job, name="cpd-gap-calibration", daemon=True)
            self._gap_job.start()
            return
        if not len(y):
            self.gap_md.content = ("_No arch-gap values for labelled scans: label scans, or switch the feature set to "
                                   "gap-plus to measure them._")
            return
        fastener_of = {r.scan.id: r.scan.fastener_id or "?" for r in ws.store.list_scans("labelled")}  # one query
        fasteners = np.array([fastener_of.get(int(i), "?") for i in ids])
        fig = go.Figure()
        for f in sorted(set(fasteners)):
            m = fasteners == f
            order = np.argsort(y[m], kind="stable")
            fig.add_trace(go.Scatter(x=y[m][order], y=gap[m][order], mode="markers+lines", name=f"fastener {f}",
                                     line=dict(width=1), marker=dict(size=6),
                                     text=[f"scan #{i}" for i in ids[m][order]]))
        fig.update_layout(
            title=dict(text=f"arch gap of {len(y)} labelled scans, {len(set(fasteners))} fasteners", font=dict(size=12)),
            xaxis=dict(title="label (°)", range=[-30, 300], tickvals=list(ANGLES_DEG)),
            yaxis=dict(title="arch gap (mm)"), margin=dict(l=50, r=10, t=40, b=40), height=320,
            showlegend=len(set(fasteners)) <= 12,
        )
        self.gap_md.content = ""
        self.gap_plot = self._put_plot(self.gap_plot, self.gap_slot, fig)

    def refresh_models(self) -> None:
        recs = self.ws.store.list_models()
        active = self.ws.active_model()
        fs = self.ws.model_features
        opts = tuple(panels.model_option(r, self.ws.model_feature_set(r)) for r in reversed(recs)) or ("(none)",)
        with self._quiet():
            if self.features_dd.value != fs:
                self.features_dd.value = fs
            self.model_dd.options = opts
            if active is not None:
                self.model_dd.value = panels.model_option(active, fs)
        self.features_md.content = panels.feature_set_markdown(fs)
        self.model_md.content = panels.model_markdown(active) if active is not None else panels.no_model_markdown(
            fs, len(recs))

    def set_feature_set(self, name: str) -> None:
        """Switch the workspace model's feature set (every browser follows)."""
        if name == self.ws.model_features:
            return
        try:
            rec = self.ws.set_model_features(name)
        except CpdError as err:
            self.notify("Cannot switch the feature set", str(err), color="red")
            return
        if rec is not None and not self.ws.store.get_predictions(rec.version):
            try:
                self.ws.predict_all(rec.version)
            except CpdError as err:
                log.warning("predictions of v%s failed: %s", rec.version, err)
        self.app.model_changed()
        self.notify("Feature set", f"Model inputs now {name!r}: "
                    + (f"suggestions from model v{rec.version}" if rec is not None else "retrain to get suggestions"),
                    auto_close=4)

    def use_model(self, option: str) -> None:
        if not option.startswith("v"):
            return
        version = int(option[1:].split(" ", 1)[0])
        try:
            model = self.ws.load_model(version)
        except CpdError as err:
            self.notify("Cannot use that model", str(err), color="red")
            return
        if model is None:
            self.notify("Cannot use that model", f"v{version} has no file", color="red")
            return
        self.ws.store.set_active_model(version)
        if not self.ws.store.get_predictions(version):
            self.ws.predict_all(version)
        self.app.model_changed()
        self.notify("Model", f"Suggestions now from model v{version}", auto_close=3)

    # -- tools -----------------------------------------------------------------------------
    def _on_scene_click(self, event: viser.SceneClickEvent) -> None:
        mode = self.pick_dd.value
        if mode == "Off":
            return
        o, d = ray_to_frame(self.T_world_scan, event.ray_origin, event.ray_direction)
        self.pick_ray(o, d)

    def pick_ray(self, origin_scan: np.ndarray, direction_scan: np.ndarray) -> np.ndarray | None:
        """Pick the displayed point nearest a scan-frame ray and update the measurement readout."""
        best: tuple[float, np.ndarray, str] | None = None
        for key, (pts, _node) in list(self.ctx.shown.items()):
            if not self.layer_visible.get(key, False) or len(pts) == 0:
                continue
            hit = nearest_to_ray(pts, origin_scan, direction_scan, max_distance_mm=5.0)
            if hit is not None and (best is None or hit[1] < best[0]):
                best = (hit[1], pts[hit[0]], key)
        if best is None:
            self.pick_md.content = "_No point near the click (only visible layers are picked)._"
            return None
        p = best[1]
        mode = self.pick_dd.value
        if mode.startswith("Distance"):
            self.picks = (self.picks + [p])[-2:]
        else:
            self.picks = [p]
        self._show_picks(best[2])
        return p

    def _show_picks(self, layer: str) -> None:
        mode = self.pick_dd.value
        p = self.picks[-1]
        T = self.result.registration.T_scan_template if self.result is not None and self.result.registration else None
        lines = [f"Picked on **{layer}**", f"- scan frame: ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) mm"]
        if T is not None:
            q = (p - T[:3, 3]) @ T[:3, :3]
            lines.append(f"- template frame: ({q[0]:.3f}, {q[1]:.3f}, {q[2]:.3f}) mm")
        segs: list[np.ndarray] = []
        if mode.startswith("Distance") and len(self.picks) == 2:
            a, b = self.picks
            lines.append(f"- **distance {distance_mm(a, b):.3f} mm** (Δ {b[0]-a[0]:.3f}, {b[1]-a[1]:.3f}, {b[2]-a[2]:.3f})")
            segs.append(np.stack([a, b]))
        elif mode.startswith("Point to"):
            pl = self.result.plane if self.result is not None else None
            if pl is None:
                lines.append("- no bolt-top plane in this run")
            else:
                d = point_to_plane_mm(p, pl.normal, pl.offset)
                lines.append(f"- **{d:+.3f} mm** from the bolt-top plane (+ is above it)")
                segs.append(np.stack([p, pl.project(p[None])[0]]))
        self.pick_md.content = "\n".join(lines)
        pts = np.asarray(self.picks, np.float32)
        self.scene.add_point_cloud("/scan/picks/m", pts, (230, 0, 120), point_size=2.0, precision="float32", point_shape="circle")
        if segs:
            self.scene.add_line_segments("/scan/picks/lines", np.asarray(segs, np.float32), (230, 0, 120), thickness=3.0,
                                         thickness_units="screen")
        else:
            with contextlib.suppress(Exception):
                self.scene.remove_by_name("/scan/picks/lines")

    def clear_picks(self) -> None:
        self.picks = []
        for n in ("/scan/picks/m", "/scan/picks/lines"):
            with contextlib.suppress(Exception):
                self.scene.remove_by_name(n)
        self.pick_md.content = "_Click a point in the 3D view._" if self.pick_dd.value != "Off" else \
            "_Choose a click mode, then click a point in the 3D view._"

    def _target_client(self) -> viser.ClientHandle | None:
        if self.client is not None:
            return self.client
        clients = list(self.app.server.get_clients().values())
        return clients[0] if clients else None

    def _download(self, name: str, content: bytes) -> None:
        if self.client is not None:
            self.client.send_file_download(name, content)
        else:
            self.app.server.send_file_download(name, content)
        self.app.last_download = (name, content)

    def screenshot(self, height: int = 720, width: int = 1280, timeout: float = 30.0) -> bytes | None:
        from cpd_viewer.gui.exports import png_bytes

        client = self._target_client()
        if client is None:
            self.notify("Screenshot", "No browser connected to render it.", color="yellow")
            return None
        try:
            img = client.get_render(height, width, transport_format="png", timeout=timeout)
        except TimeoutError:
            self.notify("Screenshot failed", f"The browser did not render within {timeout:.0f} s.", color="red")
            return None
        data = png_bytes(img)
        self._download(f"cpd_scan{self.scan_id}_{time.strftime('%Y%m%d-%H%M%S')}.png", data)
        return data

    def export_csv(self) -> bytes | None:
        try:
            data = self.ws.export_labels_csv_bytes()
        except CpdError as err:
            self.notify("Export failed", str(err), color="red")
            return None
        self._download(f"{self.ws.settings.name}_labels.csv", data)
        return data

    def export_scene(self, kind: str) -> bytes | None:
        from cpd_viewer.gui.exports import static_scene

        cam = None
        if self.client is not None:
            with contextlib.suppress(Exception):
                cam = (np.asarray(self.client.camera.position), np.asarray(self.client.camera.look_at))
        try:
            data, html = static_scene(self.scan, self.result, self.ws.template.nominal_T_scan_template,
                                      visible=dict(self.layer_visible), budget=min(self.ctx.budget, 300_000), camera=cam)
        except Exception as err:  # noqa: BLE001 - an export failure is a notification
            log.exception("scene export failed")
            self.notify("Export failed", str(err), color="red")
            return None
        name = f"cpd_scan{self.scan_id}"
        if kind == "html":
            out = html.encode("utf-8")
            self._download(f"{name}.html", out)
        else:
            out = data
            self._download(f"{name}.viser", out)
        return out

    def upload(self, name: str, content: bytes) -> None:
        try:
            res = self.ws.import_upload(name, content)
        except CpdError as err:
            self.notify("Upload failed", str(err), color="red")
            return
        if res.errors:
            self.notify("Upload failed", res.errors[0], color="red", auto_close=10)
            return
        sid = (res.added or res.existing or [None])[0]
        self.app.labels_changed(self)
        self.notify("Uploaded", f"{name}: {res.summary()}", color="green", auto_close=4)
        if sid is not None:
            self.go_to(sid)


def _default_annotator() -> str:
    try:
        return getpass.getuser() or "annotator"
    except Exception:  # noqa: BLE001 - no login name in a container
        return "annotator"


__all__ = ["FILTERS", "PICK_MODES", "Session"]
