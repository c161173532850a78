"""``ViewerApp``: the web app over a workspace, and ``serve()`` (what ``cpd-viewer serve`` runs).

Each browser gets its own ``Session`` (scan, camera, layers, sliders, labelling); the workspace
store is shared, and every write refreshes the counts of every session. One retraining job
runs at a time for the whole app.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import viser

from cpd_viewer.gui.session import CAMERA_LOOK_AT, CAMERA_POSITION, Session
from cpd_viewer.gui.training import TrainingJob
from cpd_viewer.workspace import Workspace

log = logging.getLogger(__name__)

TITLE = "cpd_viewer"


class ViewerApp:
    """The app on one ``viser.ViserServer`` and one ``Workspace``.

    Args:
        server: A running viser server.
        workspace: The workspace (store, cache, models).
        per_client: Give each browser its own session (default). False builds one server-wide
            session that every browser shares (a demo screen); tests use ``open_session(None)``.
        annotator: Default annotator name in new sessions.
        budget: Default display budget (points per cloud).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        workspace: Workspace,
        *,
        per_client: bool = True,
        annotator: str | None = None,
        budget: int = 200_000,
    ) -> None:
        self.server = server
        self.ws = workspace
        self.annotator = annotator
        self.budget = budget
        self.sessions: dict[int, Session] = {}
        self._lock = threading.RLock()
        self.last_download: tuple[str, bytes] | None = None
        self.notifications: list[tuple[str, str, str | None]] = []
        """Every notification shown (title, body, colour): a log, and what tests read."""
        self.training = TrainingJob(self)
        self.template_changed = workspace.template_changed
        server.gui.configure_theme(
            show_share_button=False,
            control_width="large",
            brand_color=(31, 119, 180),
            titlebar_content=None,
        )
        server.scene.set_up_direction("+z")
        cam = server.initial_camera
        cam.position = CAMERA_POSITION
        cam.look_at = CAMERA_LOOK_AT
        cam.near, cam.far = 1.0, 5000.0
        self.per_client = per_client
        self.shared: Session | None = None
        if per_client:
            server.on_client_connect(self._on_connect)
            server.on_client_disconnect(self._on_disconnect)
        else:
            self.shared = self.open_session(None)

    # -- sessions --------------------------------------------------------------------------
    def open_session(self, client: viser.ClientHandle | None) -> Session:
        s = Session(self, client)
        with self._lock:
            self.sessions[s.id] = s
        return s

    def _on_connect(self, client: viser.ClientHandle) -> None:
        try:
            self.open_session(client)
        except Exception:  # noqa: BLE001 - one broken tab must not take the app down
            log.exception("session for client %s failed", client.client_id)
            client.add_notification("cpd_viewer error", "This tab could not be set up; see the server log.", color="red")

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            s = self.sessions.pop(client.client_id, None)
        if s is not None:
            s.close()

    def each_session(self, fn: Callable[[Session], Any]) -> None:
        """Call ``fn`` on every session; one failing session does not stop the others."""
        with self._lock:
            sessions = list(self.sessions.values())
        for s in sessions:
            if s.closed:
                continue
            try:
                fn(s)
            except Exception:  # noqa: BLE001
                log.exception("session %s update failed", s.id)

    def session_for(self, client_id: int) -> Session | None:
        with self._lock:
            return self.sessions.get(client_id)

    # -- broadcasts after shared writes ------------------------------------------------------
    def labels_changed(self, source: Session | None = None) -> None:
        """A label or flag was written: refresh every browser's lists and counts."""
        self.each_session(lambda s: s.refresh_browser())

    def model_changed(self) -> None:
        self.each_session(lambda s: (s.refresh_models(), s.refresh_suggestion(), s.refresh_browser()))

    def config_changed(self) -> None:
        self.each_session(lambda s: (s.refresh_models(), s.refresh_suggestion(), s.refresh_counts()))

    def notify(self, title: str, body: str, *, color: str | None = None, session: Session | None = None,
               auto_close: float | None = 6.0) -> None:
        """A notification in one session's browser, or in every browser (``session`` None or shared)."""
        self.notifications.append((title, body, color))
        if session is not None and session.client is not None:
            targets = [session.client]
        else:
            targets = list(self.server.get_clients().values())
        for c in targets:
            try:
                c.add_notification(title, body, color=color, auto_close_seconds=auto_close)  # type: ignore[arg-type]
            except Exception:  # noqa: BLE001 - the tab went away
                pass
        if not targets:
            log.info("%s: %s", title, body)

    def close(self) -> None:
        self.training.shutdown()
        with self._lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for s in sessions:
            s.close()


def serve(
    workspace: str | Path | Workspace,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    shared: bool = False,
    annotator: str | None = None,
    block: bool = True,
) -> tuple[viser.ViserServer, ViewerApp]:
    """Serve the app on a workspace: print the URL to open, then sleep (when ``block``)."""
    import contextlib
    import io

    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    ws.template  # noqa: B018 - load it now: a bad template fails before the server starts
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink):  # our own banner below names the workspace too
        server = viser.ViserServer(host=host, port=port, verbose=False)
    app = ViewerApp(server, ws, per_client=not shared, annotator=annotator)
    real_port = server.get_port()
    shown_host = "127.0.0.1" if host in ("127.0.0.1", "localhost") else host
    if host == "0.0.0.0":
        shown_host = "<this machine's address>"
    counts = ws.store.counts()
    note = f" (port {port} was busy)" if real_port != port else ""
    print(f"cpd_viewer: workspace {ws.root} - {counts.total} scans, {counts.labelled} labelled", flush=True)
    print(f"cpd_viewer: open http://{shown_host}:{real_port}/ in a browser{note}   (Ctrl+C to stop)", flush=True)
    if not block:
        return server, app
    try:
        server.sleep_forever()
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
        with contextlib.redirect_stdout(sink):
            server.stop()
    return server, app
