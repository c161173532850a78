"""The app's events: what a session (or the training job) announces after a shared write.

Sessions and the training job never call the app back. They ``emit`` an ``Event`` on the
``EventBus`` they were given; the app subscribes once and fans each event out to every open
session. The dependency runs one way: app -> sessions -> bus.
"""

from __future__ import annotations

import enum
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)


class EventKind(enum.Enum):
    """What changed in the shared state."""

    LABELS = "labels"
    """A label or flag was written (or retracted), or scans were added."""
    MODEL = "model"
    """The active model or the model's feature set changed."""
    CONFIG = "config"
    """The workspace pipeline config changed."""
    TRAINING = "training"
    """The retraining job's state changed (progress, end, failure); ``payload`` is its state."""


@dataclass(frozen=True)
class Event:
    """One announcement.

    Attributes:
        kind: What changed.
        source: Id of the session that caused it (None: the app or a background job).
        payload: Kind-specific data (the ``TrainingState`` for ``TRAINING``).
    """

    kind: EventKind
    source: int | None = None
    payload: Any = None


Listener = Callable[[Event], None]


class EventBus:
    """Synchronous publish/subscribe: ``emit`` calls every listener in the caller's thread.

    A failing listener is logged and does not stop the others.
    """

    def __init__(self) -> None:
        self._listeners: list[Listener] = []
        self._lock = threading.Lock()
        self.emitted: list[Event] = []
        """Every event emitted (a log; tests read it). Payloads are not kept."""

    def subscribe(self, listener: Listener) -> Callable[[], None]:
        """Add a listener; returns a function that removes it again."""
        with self._lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return unsubscribe

    def emit(self, kind: EventKind, *, source: int | None = None, payload: Any = None) -> None:
        """Announce ``kind`` to every listener."""
        event = Event(kind, source, payload)
        with self._lock:
            listeners = list(self._listeners)
            self.emitted.append(Event(kind, source))
            del self.emitted[:-1000]
        for fn in listeners:
            try:
                fn(event)
            except Exception:  # noqa: BLE001 - one broken listener must not silence the rest
                log.exception("event listener failed on %s", kind.value)


__all__ = ["Event", "EventBus", "EventKind"]
