"""A "latest request wins" worker: one thread per session, at most one job pending.

Sliders send an update every 50 ms and viser runs sync callbacks on a thread pool, so a slow
pipeline re-run could overlap itself and finish out of order. Callbacks here only ``submit``;
the worker runs the newest job and drops the ones superseded while it was busy. A running job
can ask ``ticket.stale`` (a newer job is waiting) to skip work whose result nobody will see.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)


@dataclass
class Ticket:
    """One submitted job; ``stale`` once a newer job was submitted to the same worker."""

    id: int
    worker: LatestWorker

    @property
    def stale(self) -> bool:
        return self.worker.latest_id != self.id


class LatestWorker:
    """Runs submitted callables on one daemon thread; a pending job is replaced by a newer one.

    Args:
        name: Thread name (for debugging).
        on_error: Called with the exception when a job raises (the thread survives).
    """

    def __init__(self, name: str = "cpd-worker", on_error: Callable[[BaseException], None] | None = None) -> None:
        self.name = name
        self.on_error = on_error
        self._cv = threading.Condition()
        self._pending: tuple[Ticket, Callable[..., Any], tuple[Any, ...]] | None = None
        self._not_before = 0.0
        self._busy = False
        self._closed = False
        self._next_id = 0
        self.latest_id = -1
        self.completed = 0
        """Jobs that ran to the end (superseded-while-pending ones never run)."""
        self.dropped = 0
        """Jobs replaced before they started."""
        self._thread: threading.Thread | None = None

    def submit(self, fn: Callable[..., Any], *args: Any, settle_s: float = 0.0) -> Ticket:
        """Queue ``fn(ticket, *args)``, replacing any job that has not started yet.

        Args:
            fn: The job; called with its ``Ticket`` first.
            *args: Its arguments.
            settle_s: Start it only after this long without a newer submit (a slider burst then
                runs once, with its last value).
        """
        with self._cv:
            if self._closed:
                raise RuntimeError(f"{self.name} is closed")
            ticket = Ticket(self._next_id, self)
            self._next_id += 1
            self.latest_id = ticket.id
            if self._pending is not None:
                self.dropped += 1
            self._pending = (ticket, fn, args)
            self._not_before = time.monotonic() + max(0.0, settle_s)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self._thread.start()
            self._cv.notify_all()
        return ticket

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closed:
                    if self._pending is None:
                        self._cv.wait()
                        continue
                    wait = self._not_before - time.monotonic()
                    if wait <= 0:
                        break
                    self._cv.wait(wait)  # a newer submit moves the start on
                if self._closed and self._pending is None:
                    return
                if self._pending is None:
                    continue
                assert self._pending is not None
                ticket, fn, args = self._pending
                self._pending = None
                self._busy = True
            try:
                fn(ticket, *args)
            except BaseException as err:  # keep the worker alive; report
                log.exception("%s: job failed", self.name)
                if self.on_error is not None:
                    try:
                        self.on_error(err)
                    except Exception:  # pragma: no cover - the reporter itself failed
                        log.exception("%s: error handler failed", self.name)
            finally:
                with self._cv:
                    self._busy = False
                    self.completed += 1
                    self._cv.notify_all()

    @property
    def idle(self) -> bool:
        with self._cv:
            return not self._busy and self._pending is None

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until nothing runs or waits; False on timeout (tests and benchmarks)."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._busy and self._pending is None, timeout)

    def close(self, timeout: float | None = 5.0) -> None:
        """Drop the pending job and stop the thread after the running one."""
        with self._cv:
            self._closed = True
            self._pending = None
            self._cv.notify_all()
            t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
