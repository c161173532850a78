"""One browser's session: the coordinator of its panels, its current scan and its pipeline worker.

A ``Session`` is built on a ``GuiApi``/``SceneApi`` pair: a client's (each browser its own) or
the server's (a shared view, and what headless tests drive by setting ``handle.value``, where
callbacks get ``event.client is None``). Callbacks never use ``event.client``: the session they
belong to is bound when they are registered.

The panels live in ``cpd_viewer.gui.tabs`` (scan browser, labelling, layers, pipeline, model,
tools, line), each with its own small state. The session holds what they share (the scan shown, the
pipeline result, the config, the draw context), runs the pipeline in its latest-request-wins
worker, and talks to the rest of the app only through its ``AppContext``: writes go to the
workspace, announcements to the event bus, retrains to the shared training job.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
import viser.transforms as vtf

from cpd_viewer.config import PipelineConfig, config_hash
from cpd_viewer.errors import CpdError
from cpd_viewer.gui.client_js import keyboard_js, run_js
from cpd_viewer.gui.draw import LAYERS, DrawContext, clear, clear_layer, draw, draw_arch_gap, world_from_scan
from cpd_viewer.gui.events import Event, EventKind
from cpd_viewer.gui.tabs.label import ANNOTATOR_KEY, HOTKEYS, LabelPanel
from cpd_viewer.gui.tabs.layers import CAMERA_LOOK_AT, CAMERA_POSITION, COLOR_MODES, LayersTab
from cpd_viewer.gui.tabs.line import LineTab
from cpd_viewer.gui.tabs.model import ModelTab
from cpd_viewer.gui.tabs.pipeline import PipelineTab
from cpd_viewer.gui.tabs.review import ReviewTab
from cpd_viewer.gui.tabs.scans import FILTERS, MAX_OPTIONS, STATE_OPTIONS, ScanBrowser
from cpd_viewer.gui.tabs.template import TemplateTab
from cpd_viewer.gui.tabs.tools import PICK_MODES, PICK_NODES, ToolsTab
from cpd_viewer.gui.worker import LatestWorker, Ticket
from cpd_viewer.store import leases

if TYPE_CHECKING:
    from cpd_viewer.gui.context import AppContext
    from cpd_viewer.pipeline import PipelineResult
    from cpd_viewer.scan import Scan
    from cpd_viewer.store import ScanRow

log = logging.getLogger(__name__)
# A tab closed while its worker was drawing: viser warns that the messages go nowhere. Expected; quiet.
warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection", category=UserWarning)


SLIDER_SETTLE_S = 0.06
"""A parameter change runs after this long without a newer one (viser sends slider moves at most
every 50 ms): a burst of slider steps costs one pipeline run and one redraw."""


class Session:
    """Per-browser state and GUI. ``client`` is None for a server-wide (shared or test) session.

    Args:
        context: What every session shares (server, workspace, events, training, limits).
        client: The browser, or None for a server-wide session.
        annotator: The annotator name to start with (None: the browser's remembered name or
            the command line's; labelling asks for one while it is empty).
        annotator_fixed: The name comes from the access token and cannot be edited.
    """

    def __init__(
        self,
        context: AppContext,
        client: viser.ClientHandle | None,
        *,
        annotator: str | None = None,
        annotator_fixed: bool = False,
    ) -> None:
        self.context = context
        self.ws = context.ws
        self.client = client
        self.gui: viser.GuiApi = client.gui if client is not None else context.server.gui
        self.scene: viser.SceneApi = client.scene if client is not None else context.server.scene
        self.id = client.client_id if client is not None else -1
        self.lock = threading.RLock()
        self.cfg: PipelineConfig = self.ws.cfg
        self.scan_id: int | None = None
        self.row: ScanRow | None = None
        self.scan: Scan | None = None
        self.loaded_id: int | None = None
        self.result: PipelineResult | None = None
        self.last_update_ms: float | None = None
        self.last_timing: dict[str, float] = {}
        self.updates = 0
        self.closed = False
        self._suppress = False  # set while the code (not the user) changes widget values
        self.worker = LatestWorker(f"cpd-session-{self.id}", on_error=self._worker_error)
        self.prefetcher = LatestWorker(f"cpd-prefetch-{self.id}")
        """Loads and runs the scan auto-advance would show next while the annotator looks at this one."""
        self._prefetch_lock = threading.Lock()
        self._prefetched: dict[int, tuple[str, Any, Any]] = {}  # scan id -> (config hash, Scan, PipelineResult)
        self._prefetching: dict[int, threading.Event] = {}
        self.prefetch_hits = 0
        self._skip_event: EventKind | None = None
        """An event this session emits but need not refresh for (``emit(refresh_self=False)``)."""
        self._new_scan_shown = True
        """False from loading a new scan until a run of it is drawn: that run refreshes the scan's
        panels, suggestion and prefetch even when the load's own run was superseded."""
        self.T_world_scan = world_from_scan(self.ws.template.nominal_T_scan_template)
        self.ctx = DrawContext(self.scene, budget=context.budget)
        self.template_used: Any = None
        """The template of the last pipeline run (the scan's fastener type's)."""
        self.arch_gap_mm: float | None = None
        """The arch gap of the shown result (mm) while the arch-gap layer is on."""
        self._build_scene()
        # Main panel (right): scan browser, labelling.
        self.browser = ScanBrowser(self)
        self.labelling = LabelPanel(
            self, annotator if annotator is not None else context.annotator, annotator_fixed=annotator_fixed
        )
        # The stage inspector: a second panel, docked on the left.
        self.side = self.gui.add_panel()
        with self.side.add_tab("Layers", viser.Icon.STACK_2):
            self.layers = LayersTab(self)
        with self.side.add_tab("Pipeline", viser.Icon.ADJUSTMENTS):
            self.pipeline = PipelineTab(self)
        with self.side.add_tab("Model", viser.Icon.BRAIN):
            self.model = ModelTab(self)
        with self.side.add_tab("Tools", viser.Icon.TOOL):
            self.tools = ToolsTab(self)
        with self.side.add_tab("Review", viser.Icon.USERS):
            self.review = ReviewTab(self)
        with self.side.add_tab("Template", viser.Icon.SHAPE):
            self.template_tab = TemplateTab(self)
        with self.side.add_tab("Line", viser.Icon.ROUTE):
            self.line = LineTab(self)
        with contextlib.suppress(Exception):  # placement is cosmetic
            self.gui.main_panel.dock_right()
            self.gui.main_panel.set_width(400)
            self.side.dock_left()
            self.side.set_width(400)
        if client is not None:
            run_js(client, keyboard_js({"Jump to (id or name)": "Jump"}))
            self.layers.detect_renderer()
        self.browser.refresh()
        self.model.refresh_models()
        self.model.show_training(context.training.state)
        # The first unlabelled scan nobody else has open, leased in one transaction (two tabs
        # opening at once do not both get it).
        first = leases.claim_first(self.ws.store, self.ws.store.scan_ids("unlabelled"), self.holder)
        if first is None:
            first = self.browser.filter_ids[0] if self.browser.filter_ids else None
        if first is not None:
            self.go_to(first)
        else:
            self.browser.info_md.content = (
                "**No scans in this workspace yet.** Upload one (side panel, Tools tab) or run "
                f"`cpd-viewer import {self.ws.root} SCANS...`."
            )

    def _build_scene(self) -> None:
        se3 = vtf.SE3.from_matrix(self.T_world_scan)
        self.scene.set_up_direction("+z")
        # No shadows: a point cloud's shadow on the grid says nothing, and the shadow map renders
        # the whole scene a second time every frame (in software WebGL ~100 ms of a ~450 ms frame).
        self.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.scene.add_grid(
            "/grid",
            width=400.0,
            height=400.0,
            cell_size=10.0,
            section_size=50.0,
            position=(0.0, 0.0, -28.0),
            cell_color=(220, 220, 220),
            section_color=(170, 170, 170),
            shadow_opacity=0.0,
        )
        self.scene.add_frame("/scan", show_axes=False, wxyz=se3.rotation().wxyz, position=se3.translation())
        self.layer_nodes = {}
        for layer in LAYERS:
            self.layer_nodes[layer.key] = self.scene.add_frame(
                f"/scan/{layer.key}", show_axes=False, visible=layer.visible
            )
        self.scene.on_click()(lambda e: self.tools.on_scene_click(e))
        if self.client is not None:
            cam = self.client.camera
            with contextlib.suppress(Exception):
                cam.near, cam.far = 1.0, 5000.0
                cam.up_direction = (0.0, 0.0, 1.0)
                cam.position = CAMERA_POSITION
                cam.look_at = CAMERA_LOOK_AT

    def close(self) -> None:
        """Stop the worker and give up this browser's scan lease (the browser went away)."""
        self.closed = True
        self.worker.close(timeout=2.0)
        self.template_tab.close()
        self.prefetcher.close(timeout=2.0)
        try:
            leases.release(self.ws.store, self.holder)
        except Exception:  # noqa: BLE001 - the store is closing too
            log.debug("lease release failed", exc_info=True)

    @property
    def holder(self) -> str:
        """This browser's id in the scan leases."""
        return f"session#{self.id}"

    def held_by_others(self) -> set[int]:
        """Scans another browser has open (not served to this one by next / auto-advance)."""
        return set(leases.held_by_others(self.ws.store, self.holder))

    # -- helpers the panels share ------------------------------------------------------------
    def user(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run a widget callback unless the change came from this code."""
        if not self._suppress:
            fn(*args)

    @contextlib.contextmanager
    def quiet(self) -> Iterator[None]:
        """Change widget values without running their callbacks."""
        prev, self._suppress = self._suppress, True
        try:
            yield
        finally:
            self._suppress = prev

    def emit(self, kind: EventKind, *, refresh_self: bool = True) -> None:
        """Announce a shared change (every session refreshes; this one's scan browser too unless
        ``refresh_self`` is False: it is about to refresh for another reason)."""
        if not refresh_self:
            self._skip_event = kind
        try:
            self.context.events.emit(kind, source=self.id)
        finally:
            self._skip_event = None

    def notify(self, title: str, body: str, *, color: str | None = None, auto_close: float | None = 6.0) -> None:
        """A notification in this browser (every browser for the server-wide session)."""
        self.context.notifier.notify(title, body, color=color, client=self.client, auto_close=auto_close)

    def target_client(self) -> viser.ClientHandle | None:
        """The browser that renders for this session (the first connected one for a shared view)."""
        if self.client is not None:
            return self.client
        clients = list(self.context.server.get_clients().values())
        return clients[0] if clients else None

    def download(self, name: str, content: bytes) -> None:
        """Send a file to this browser (every browser for the server-wide session)."""
        if self.client is not None:  # saved at once: no notification with a link to click
            self.client.send_file_download(name, content, save_immediately=True)
        else:
            self.context.server.send_file_download(name, content, save_immediately=True)
        self.context.last_download = (name, content)
        self.context.downloads.append(name)

    @property
    def annotator(self) -> str:
        """The name this browser's labels are stored under ('' until given)."""
        return self.labelling.annotator

    @property
    def cfg_hash(self) -> str:
        """Hash of this browser's pipeline config."""
        return config_hash(self.cfg)

    def row_of(self, scan_id: int) -> ScanRow | None:
        """The store's row of a scan (its label, flags, features state)."""
        return self.ws.store.scan_row(scan_id, config_hash=self.ws.config_hash)

    def _worker_error(self, err: BaseException) -> None:
        if self.closed:
            return
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        self.pipeline.show_error(msg)
        self.notify("Pipeline error", msg, color="red")

    # -- events --------------------------------------------------------------------------------
    def on_event(self, event: Event) -> None:
        """Refresh what a shared change affects (the app calls this for every event)."""
        k = event.kind
        if k is EventKind.LABELS:
            if not (event.source == self.id and k is self._skip_event):
                self.browser.refresh()
            if self.review.md.content != "_Press Refresh._":
                self.review.refresh()
        elif k is EventKind.MODEL:
            self.model.refresh_models()
            self.labelling.refresh_suggestion()
            self.browser.refresh()
        elif k is EventKind.CONFIG:
            if (
                self.scan_id is not None
                and self.template_used is not None
                and self.ws.template_of(self.scan_id) is not self.template_used
            ):
                self.result = None  # a new version of the template: nothing of the old run is reused
                with self._prefetch_lock:
                    self._prefetched.clear()
                self.request_update("template")
            self.model.refresh_models()
            self.labelling.refresh_suggestion()
            self.browser.refresh_counts()
        elif k is EventKind.TRAINING and event.payload is not None:
            self.model.show_training(event.payload)

    # -- the scan shown ------------------------------------------------------------------------
    def go_to(self, scan_id: int) -> None:
        """Show a scan: panels now, cloud and pipeline in the worker."""
        with self.lock:
            if self.scan_id != scan_id:
                self.labelling.scan_changed()
                self.tools.picks = []
                if self.scan_id is not None:
                    leases.release(self.ws.store, self.holder, self.scan_id)
            leases.claim(self.ws.store, scan_id, self.holder, force=True)  # shown here: not served to others
            self.scan_id = scan_id
            self.row = self.row_of(scan_id)
            self.labelling.preset_direction(scan_id)
        self.browser.refresh()
        self.request_update("scan")  # the load starts first; the suggestion is read meanwhile
        self.labelling.refresh_suggestion()

    def refresh_scan_panels(self) -> None:
        """The scan header and its label history."""
        sid = self.scan_id
        if sid is None:
            return
        scan = self.scan if self.loaded_id == sid else None
        units = None
        if scan is not None:
            units = scan.units_in_file + (" (auto-detected)" if scan.units_reason.startswith("auto") else "")
        self.browser.show_info(self.row, None if scan is None else scan.n_points, units)
        self.labelling.show_history(sid)
        self.labelling.show_flags(self.row.flags if self.row is not None else ())

    # -- intents (the panels' own methods; here for callers that hold the session) ---------------
    def label(self, angle_deg: int) -> int | None:
        """Label the shown scan (see ``LabelPanel.label``)."""
        return self.labelling.label(angle_deg)

    def undo(self) -> None:
        """Undo this browser's last label or flag."""
        self.labelling.undo()

    def next(self) -> None:
        """Next scan of the filter."""
        self.browser.next()

    def previous(self) -> None:
        """Previous scan of the filter."""
        self.browser.previous()

    def next_useful(self) -> None:
        """The most useful scan to label next."""
        self.browser.next_useful()

    def jump(self, text: str) -> None:
        """Go to a scan by id or file name."""
        self.browser.jump(text)

    def set_layer(self, key: str, on: bool | None = None) -> None:
        """Show or hide a stage layer."""
        self.layers.set_layer(key, on)

    def pick_ray(self, origin_scan: np.ndarray, direction_scan: np.ndarray) -> np.ndarray | None:
        """Pick the displayed point nearest a scan-frame ray (see ``ToolsTab.pick_ray``)."""
        return self.tools.pick_ray(origin_scan, direction_scan)

    def screenshot(self, height: int = 720, width: int = 1280, timeout: float = 30.0) -> bytes | None:
        """Render this browser's view to a PNG and download it."""
        return self.tools.screenshot(height, width, timeout)

    # -- the pipeline --------------------------------------------------------------------------
    def request_update(self, reason: str) -> Ticket | None:
        """Ask the worker to (load and) run the pipeline for the current scan and config."""
        if self.scan_id is None or self.closed:
            return None
        self.pipeline.show_running()
        settle = SLIDER_SETTLE_S if reason in ("params", "display") else 0.0  # a burst runs once, with its last value
        return self.worker.submit(self._job, self.scan_id, self.cfg, reason, time.perf_counter(), settle_s=settle)

    def _atomic(self) -> contextlib.AbstractContextManager:
        return self.context.server.atomic() if self.client is None else self.client.atomic()

    # -- prefetch --------------------------------------------------------------------------------
    def prefetch(self, scan_id: int | None, cfg: PipelineConfig) -> None:
        """Load and run ``scan_id`` in the background (the next job that shows it uses the result)."""
        if scan_id is None or self.closed or scan_id == self.loaded_id:
            return
        h = config_hash(cfg)
        with self._prefetch_lock:
            got = self._prefetched.get(scan_id)
            if (got is not None and got[0] == h) or scan_id in self._prefetching:
                return
        self.prefetcher.submit(self._prefetch_job, scan_id, cfg, h)

    def _prefetch_job(self, ticket: Ticket, scan_id: int, cfg: PipelineConfig, h: str) -> None:
        from cpd_viewer.pipeline import run_pipeline

        done = threading.Event()
        with self._prefetch_lock:
            self._prefetching[scan_id] = done
        try:
            scan = self.ws.load_scan(scan_id)
            res = run_pipeline(scan, self.ws.template_of(scan_id), cfg)
            with self._prefetch_lock:
                self._prefetched = {k: v for k, v in self._prefetched.items() if k == self.loaded_id}
                self._prefetched[scan_id] = (h, scan, res)
        except Exception as err:  # noqa: BLE001 - the real job reports it when the scan is shown
            log.debug("prefetch of #%s failed: %s", scan_id, err)
        finally:
            with self._prefetch_lock:
                self._prefetching.pop(scan_id, None)
            done.set()

    def _take_prefetched(self, scan_id: int, cfg: PipelineConfig) -> tuple[Any, Any] | None:
        """(Scan, PipelineResult or None) prefetched for ``scan_id``; waits for a prefetch under way."""
        with self._prefetch_lock:
            ev = self._prefetching.get(scan_id)
        if ev is not None:
            ev.wait(60.0)
        with self._prefetch_lock:
            got = self._prefetched.pop(scan_id, None)
        if got is None:
            return None
        self.prefetch_hits += 1
        h, scan, res = got
        return scan, (res if h == config_hash(cfg) else None)

    def _draw_new_scan(self, scan: Any) -> None:
        """Clear the last scan's layers and picks, draw the new scan's cloud (inside ``_atomic``)."""
        clear(self.ctx)
        for n in PICK_NODES:
            with contextlib.suppress(Exception):
                self.scene.remove_by_name(n)
        draw(scan, self.ctx)

    def _job(self, ticket: Ticket, scan_id: int, cfg: PipelineConfig, reason: str, t_request: float) -> None:
        from cpd_viewer.pipeline import run_pipeline

        t0 = time.perf_counter()
        new_scan = self.loaded_id != scan_id
        tpl = self.ws.template_of(scan_id)  # the scan's fastener type's
        ready = None
        fresh = None  # a new scan whose result is ready: drawn with it in one client update
        if new_scan:
            hit = self._take_prefetched(scan_id, cfg)
            scan, ready = hit if hit is not None else (self.ws.load_scan(scan_id), None)
            if ready is not None and ready.template_name != tpl.name:
                ready = None
            if ticket.stale or self.closed:
                return
            if ready is None:  # the scan now, its stages when they are computed
                with self._atomic():
                    self._draw_new_scan(scan)
            else:
                fresh = scan
            self.scan, self.loaded_id, self.result = scan, scan_id, None
            self._new_scan_shown = False  # until a run of it is drawn (a newer request may cut this one short)
        elif reason in ("display", "layer"):
            assert self.scan is not None
            self.ctx.drawn.clear()
            draw(self.scan, self.ctx)
        scan = self.scan
        assert scan is not None
        t_load = time.perf_counter()
        if ready is not None:
            res = ready
        else:
            res = run_pipeline(scan, tpl, cfg, previous=self.result if tpl is self.template_used else None)
        self.template_used = tpl
        t_run = time.perf_counter()
        self.result = res  # newer jobs reuse its stages even if we do not draw it
        if ticket.stale or self.closed:
            return
        gap_desc = self._arch_gap(res) if self.layers.layer_visible.get("gap") else None
        with self._atomic():
            # One update, so software WebGL renders the new scan once, not once per message batch.
            if fresh is not None:
                self._draw_new_scan(fresh)
            draw(res, self.ctx)
            self.pipeline.draw_profile(res)
            if gap_desc is not None:
                draw_arch_gap(gap_desc, res, (tpl.midpoint_gap or {}).get("block_top_box"), self.ctx)
            else:
                clear_layer(self.ctx, "gap")
        t_draw = time.perf_counter()
        self.last_update_ms = (t_draw - t_request) * 1e3
        self.last_timing = {
            "load_ms": (t_load - t0) * 1e3,
            "pipeline_ms": (t_run - t_load) * 1e3,
            "draw_ms": (t_draw - t_run) * 1e3,
            "total_ms": self.last_update_ms,
        }
        self.updates += 1
        self.pipeline.show_result(res, self.last_timing, self.arch_gap_mm if gap_desc is not None else None)
        self.layers.refresh_legend()
        new_scan = new_scan or not self._new_scan_shown  # the first completed run of a new scan
        self._new_scan_shown = True
        if new_scan:
            self.refresh_scan_panels()
        if new_scan or reason == "template":
            self.template_tab.scan_changed(res)
        # Feed the cache when looking at the workspace config (the features are then free).
        if res.config_hash == self.ws.config_hash:
            try:
                if not self.ws.has_features(scan_id):
                    self.ws.record_result(scan_id, res)
            except CpdError as err:
                log.warning("cannot cache features: %s", err)
            if new_scan or self.labelling.suggestion is None:
                self.labelling.refresh_suggestion()
        if new_scan and not ticket.stale:
            try:
                self.prefetch(self.labelling.next_after_label(scan_id), cfg)
            except Exception:  # noqa: BLE001 - a prefetch is only a head start
                log.debug("prefetch scheduling failed", exc_info=True)

    def _arch_gap(self, res: PipelineResult) -> Any:
        """The gap-plus descriptors of ``res`` (``compute_descriptors`` reuses them for the same
        result; None when not measurable)."""
        if not res.ok:
            self.arch_gap_mm = None
            return None
        from cpd_viewer.descriptors import compute_descriptors

        try:
            desc = compute_descriptors(
                res, self.ws.template_of(self.scan_id) if self.scan_id is not None else self.ws.template
            )
        except (ValueError, np.linalg.LinAlgError) as err:
            log.warning("arch gap: %s", err)
            desc = None
        g = None if desc is None else desc.gap.gap_mm
        self.arch_gap_mm = float(g) if g is not None and np.isfinite(g) else None
        return desc

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until the worker has nothing to do; False on timeout (tests, benchmarks)."""
        return self.worker.wait_idle(timeout)


__all__ = [
    "ANNOTATOR_KEY",
    "CAMERA_LOOK_AT",
    "CAMERA_POSITION",
    "COLOR_MODES",
    "FILTERS",
    "HOTKEYS",
    "MAX_OPTIONS",
    "PICK_MODES",
    "STATE_OPTIONS",
    "Session",
]
