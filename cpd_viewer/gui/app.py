"""``ViewerApp``: the web app over a workspace, and ``serve()`` (what ``cpd-viewer serve`` runs).

Each browser signs in (``cpd_viewer.gui.auth``), then gets its own ``Session`` (scan, camera,
layers, sliders, labelling); the workspace store is shared. Sessions announce shared writes on
the event bus and the app fans every event out to every session (so a label written in one tab
refreshes the counts of all). One retraining job runs at a time for the whole app.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import viser

from cpd_viewer.errors import CpdError
from cpd_viewer.gui.auth import AccessPolicy, Identity, SignIn, is_loopback
from cpd_viewer.gui.context import AppContext, Notifier
from cpd_viewer.gui.events import Event, EventBus
from cpd_viewer.gui.session import CAMERA_LOOK_AT, CAMERA_POSITION, Session
from cpd_viewer.gui.training import TrainingJob
from cpd_viewer.gui.uploads import UploadGuard, UploadLimits
from cpd_viewer.workspace import Workspace

log = logging.getLogger(__name__)

TITLE = "cpd_viewer"


class ServeError(CpdError):
    """``serve`` options that cannot work together (one line, for the CLI)."""


class ViewerApp:
    """The app on one ``viser.ViserServer`` and one ``Workspace``.

    Args:
        server: A running viser server.
        workspace: The workspace (store, cache, models).
        per_client: Give each browser its own session (default). False builds one server-wide
            session that every browser shares (a demo screen); tests use ``open_session(None)``.
        annotator: The annotator name of every session (None: each browser is asked).
        budget: Default display budget (points per cloud).
        software_budget: The budget of a browser whose WebGL renders in software (detected per
            browser, shown in its Layers tab); None: ``budget`` everywhere.
        access: Access tokens (default: none needed).
        limits: Upload size and scan-count limits.
        storage_timeout_s: How long sign-in waits for a browser's localStorage answers.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        workspace: Workspace,
        *,
        per_client: bool = True,
        annotator: str | None = None,
        budget: int = 150_000,
        software_budget: int | None = 25_000,
        access: AccessPolicy | None = None,
        limits: UploadLimits | None = None,
        storage_timeout_s: float = 3.0,
    ) -> None:
        self.server = server
        self.ws = workspace
        self.per_client = per_client
        self.sessions: dict[int, Session] = {}
        self.signins: dict[int, SignIn] = {}
        self._lock = threading.RLock()
        self.storage_timeout_s = storage_timeout_s
        events = EventBus()
        notifier = Notifier(self._broadcast_targets)
        self.context = AppContext(
            server=server,
            ws=workspace,
            events=events,
            notifier=notifier,
            training=TrainingJob(workspace, events, notifier),
            access=access or AccessPolicy.open(),
            limits=limits or UploadLimits(),
            budget=budget,
            software_budget=software_budget,
            annotator=annotator,
            template_changed=workspace.template_changed,
        )
        self.uploads = UploadGuard(
            self.context.limits, lambda: self.ws.store.counts().total, on_refused=self._upload_refused
        )
        self.context.upload_guard = self.uploads
        events.subscribe(self._on_event)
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
        self.shared: Session | None = None
        if per_client:
            server.on_client_connect(self._on_connect)
            server.on_client_disconnect(self._on_disconnect)
        else:
            if self.context.access.required:
                raise ServeError(
                    "a shared view shows one GUI to every connection and cannot ask for an access token: "
                    "use --shared on a loopback host only"
                )
            self.shared = self.open_session(None)
            self.uploads.attach(server.gui, server._websock_server, None)  # noqa: SLF001

    # -- what tests and tools read -----------------------------------------------------------
    @property
    def training(self) -> TrainingJob:
        """The app's one retraining job."""
        return self.context.training

    @property
    def events(self) -> EventBus:
        """The event bus sessions announce shared writes on."""
        return self.context.events

    @property
    def notifications(self) -> list[tuple[str, str, str | None]]:
        """Every notification shown (title, body, colour)."""
        return self.context.notifier.log

    @property
    def last_download(self) -> tuple[str, bytes] | None:
        """The last file sent to a browser (name, content)."""
        return self.context.last_download

    # -- sessions --------------------------------------------------------------------------
    def open_session(self, client: viser.ClientHandle | None, identity: Identity | None = None) -> Session:
        """Build a session for ``client`` (None: the server-wide one) and register it."""
        ident = identity or Identity(self.context.annotator)
        s = Session(self.context, client, annotator=ident.annotator, annotator_fixed=ident.fixed)
        with self._lock:
            self.sessions[s.id] = s
        return s

    def _on_connect(self, client: viser.ClientHandle) -> None:
        def signed_in(identity: Identity) -> None:
            with self._lock:
                self.signins.pop(client.client_id, None)
                if client.client_id not in self.server.get_clients():
                    return  # gone while signing in
            try:
                self.open_session(client, identity)
                self.uploads.attach(client.gui, client._websock_connection, client)  # noqa: SLF001
            except Exception:  # noqa: BLE001 - one broken tab must not take the app down
                log.exception("session for client %s failed", client.client_id)
                client.add_notification(
                    "cpd_viewer error", "This tab could not be set up; see the server log.", color="red"
                )

        gate = SignIn(
            client, self.context.access, self.context.annotator, signed_in, storage_timeout_s=self.storage_timeout_s
        )
        with self._lock:
            self.signins[client.client_id] = gate
        gate.start()

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            s = self.sessions.pop(client.client_id, None)
            gate = self.signins.pop(client.client_id, None)
        if gate is not None:
            gate.close()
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
        """The session of a connected browser (None before it signed in)."""
        with self._lock:
            return self.sessions.get(client_id)

    def _upload_refused(self, client_id: int, message: str) -> None:
        client = self.server.get_clients().get(client_id)
        self.context.notifier.notify("Upload refused", message, color="red", client=client, auto_close=10)

    def _on_event(self, event: Event) -> None:
        self.each_session(lambda s: s.on_event(event))

    def _broadcast_targets(self) -> list[viser.ClientHandle]:
        if not self.per_client:
            return list(self.server.get_clients().values())
        with self._lock:
            return [s.client for s in self.sessions.values() if s.client is not None and not s.closed]

    def notify(self, title: str, body: str, *, color: str | None = None, auto_close: float | None = 6.0) -> None:
        """A notification in every signed-in browser."""
        self.context.notifier.notify(title, body, color=color, broadcast=True, auto_close=auto_close)

    def close(self) -> None:
        """Stop training and every session's worker."""
        self.training.shutdown()
        with self._lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
            gates = list(self.signins.values())
            self.signins.clear()
        for g in gates:
            g.close()
        for s in sessions:
            s.close()


def access_for(host: str, tokens: list[str] | tuple[str, ...]) -> AccessPolicy:
    """The access policy of a server on ``host``: the given tokens; none needed on loopback;
    one generated token on any other host.

    Raises:
        ServeError: A token spec that cannot be used.
    """
    try:
        if tokens:
            return AccessPolicy.from_specs(list(tokens))
    except ValueError as err:
        raise ServeError(f"--token {err}") from err
    return AccessPolicy.open() if is_loopback(host) else AccessPolicy.generated()


def _tell(line: str) -> None:
    """One line to the terminal of ``cpd-viewer serve`` (the URL to open), flushed at once."""
    print(line, flush=True)  # noqa: T201 - serve() is the CLI's foreground server: its URL goes to the terminal


def serve(
    workspace: str | Path | Workspace,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    shared: bool = False,
    annotator: str | None = None,
    tokens: list[str] | tuple[str, ...] = (),
    limits: UploadLimits | None = None,
    block: bool = True,
) -> tuple[viser.ViserServer, ViewerApp]:
    """Serve the app on a workspace: print the URL to open, then sleep (when ``block``).

    Args:
        workspace: The workspace directory (or an open one).
        host: Address to listen on. Anything but loopback needs an access token: ``tokens``,
            or one generated and printed in the URL.
        port: Port (the next free one when busy).
        shared: One view for every browser (loopback only).
        annotator: The annotator name of every browser (None: each browser is asked).
        tokens: Access tokens, ``TOKEN`` or ``NAME=TOKEN`` (the browser then labels as NAME).
        limits: Upload limits.
        block: Sleep until Ctrl+C (False: return the running server, for tests).

    Raises:
        ServeError: A bad token, or ``shared`` with a token.
    """
    import contextlib
    import io

    access = access_for(host, tokens)
    if shared and access.required:
        raise ServeError(f"--shared cannot be protected by an access token; serve it on 127.0.0.1, not {host}")
    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    ws.template  # noqa: B018 - load it now: a bad template fails before the server starts
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink):  # our own banner below names the workspace too
        server = viser.ViserServer(host=host, port=port, verbose=False)
    app = ViewerApp(server, ws, per_client=not shared, annotator=annotator, access=access, limits=limits)
    real_port = server.get_port()
    shown_host = "127.0.0.1" if host in ("127.0.0.1", "localhost") else host
    if host in ("0.0.0.0", "::"):
        shown_host = "<this machine's address>"
    counts = ws.store.counts()
    note = f" (port {port} was busy)" if real_port != port else ""
    _tell(f"cpd_viewer: workspace {ws.root} - {counts.total} scans, {counts.labelled} labelled")
    if access.required:
        first = next(iter(access.tokens))
        _tell(f"cpd_viewer: open http://{shown_host}:{real_port}/?token={first} in a browser{note}   (Ctrl+C to stop)")
        named = [n for n in access.tokens.values() if n]
        _tell(
            f"cpd_viewer: access needs a token ({len(access.tokens)} accepted"
            + (f"; {', '.join(sorted(named))} sign in under their own names" if named else "")
            + "); a browser without it is asked for it"
        )
    else:
        _tell(f"cpd_viewer: open http://{shown_host}:{real_port}/ in a browser{note}   (Ctrl+C to stop)")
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
