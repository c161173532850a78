"""What every session shares: the server, the workspace, the event bus, notifications, options.

The app builds one ``AppContext`` and hands it to each ``Session`` (and to the training job).
Sessions talk to the rest of the app only through it: they emit events on ``events``, show
notices through ``notifier``, start retrains on ``training``; they never hold the app.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import viser

from cpd_viewer.gui.events import EventBus

if TYPE_CHECKING:
    from cpd_viewer.gui.auth import AccessPolicy
    from cpd_viewer.gui.training import TrainingJob
    from cpd_viewer.gui.uploads import UploadGuard, UploadLimits
    from cpd_viewer.workspace import Workspace

log = logging.getLogger(__name__)


class Notifier:
    """Notifications to one browser or to every signed-in browser, with a log.

    Args:
        broadcast_targets: Returns the clients a broadcast goes to (the app's signed-in
            sessions' clients; every client of a shared view).
    """

    def __init__(self, broadcast_targets: Callable[[], list[viser.ClientHandle]]) -> None:
        self._targets = broadcast_targets
        self._lock = threading.Lock()
        self.log: list[tuple[str, str, str | None]] = []
        """Every notification shown (title, body, colour): what tests read."""

    def notify(
        self,
        title: str,
        body: str,
        *,
        color: str | None = None,
        client: viser.ClientHandle | None = None,
        broadcast: bool = False,
        auto_close: float | None = 6.0,
    ) -> None:
        """Show a notification.

        Args:
            title: Bold first line.
            body: The message.
            color: viser colour name (``"red"``, ``"green"``, ...), None for the default.
            client: The browser to show it in. None with ``broadcast`` False: every browser of
                the broadcast targets (the server-wide session's case).
            broadcast: Show it in every signed-in browser.
            auto_close: Seconds until it closes by itself (None: stays until closed).
        """
        with self._lock:
            self.log.append((title, body, color))
        targets = [client] if client is not None and not broadcast else self._targets()
        for c in targets:
            with contextlib.suppress(Exception):  # the tab went away
                c.add_notification(title, body, color=color, auto_close_seconds=auto_close)  # type: ignore[arg-type]
        if not targets:
            log.info("%s: %s", title, body)


@dataclass
class AppContext:
    """The shared state a session works with (one per app)."""

    server: viser.ViserServer
    ws: Workspace
    events: EventBus
    notifier: Notifier
    training: TrainingJob
    access: AccessPolicy
    limits: UploadLimits
    budget: int = 150_000
    """Default display budget (points per cloud) of new sessions."""
    software_budget: int | None = 25_000
    """The display budget of a browser that renders WebGL in software (no GPU: a frame of the
    default budget takes ~0.4 s there); None keeps ``budget`` everywhere."""
    annotator: str | None = None
    """The annotator given on the command line (None: each browser is asked)."""
    template_changed: bool = False
    """The fastener template changed since the workspace was made (a warning in every session)."""
    last_download: tuple[str, bytes] | None = None
    """The last file sent to a browser (name, content): what tests read."""
    downloads: list[str] = field(default_factory=list)
    """Names of every file sent to a browser."""
    upload_guard: UploadGuard | None = None
    """Refuses oversized uploads early and knows each upload's browser toast."""


__all__ = ["AppContext", "Notifier"]
