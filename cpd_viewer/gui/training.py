"""In-app retraining: one background job at a time (``ThreadPoolExecutor(max_workers=1)``).

The job is ``Workspace.retrain`` (GUI-free, shared with the CLI); this module only relays its
progress as ``TRAINING`` events (every session shows the progress bar and the live loss curve) at
most ~8 times a second, and its end (a ``MODEL`` event: metrics, parity plot, new model version)
or its failure (a notification, never a crash).
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from cpd_viewer.gui.events import EventBus, EventKind
from cpd_viewer.workspace import Progress, RetrainResult

if TYPE_CHECKING:
    import viser

    from cpd_viewer.gui.context import Notifier
    from cpd_viewer.workspace import Workspace

log = logging.getLogger(__name__)


@dataclass
class TrainingState:
    """What the Model tab of every session shows."""

    running: bool = False
    fraction: float = 0.0
    message: str = ""
    curve_label: str = ""
    epochs: list[float] = field(default_factory=list)
    train_rmse: list[float] = field(default_factory=list)
    val_rmse: list[float] = field(default_factory=list)
    result: RetrainResult | None = None
    error: str | None = None


class TrainingJob:
    """Starts ``Workspace.retrain`` in the background and announces its progress on the bus.

    Args:
        ws: The workspace whose labels train the model.
        events: Where ``TRAINING`` (state changes) and ``MODEL`` (a new model) events go.
        notifier: For the end-of-training and failure notifications.
        min_interval_s: Progress events at most this often (the last one always goes out).
    """

    def __init__(self, ws: Workspace, events: EventBus, notifier: Notifier, *, min_interval_s: float = 0.12) -> None:
        self.ws = ws
        self.events = events
        self.notifier = notifier
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cpd-retrain")
        self.state = TrainingState()
        self.cancel = threading.Event()
        self.future: Future | None = None
        self._lock = threading.Lock()
        self._last_push = 0.0
        self._min_interval = min_interval_s
        self._curve_key: tuple | None = None
        self._t_start = time.monotonic()

    @property
    def running(self) -> bool:
        return self.state.running

    def start(self, starter: viser.ClientHandle | None = None) -> bool:
        """Start a retrain unless one is running.

        Args:
            starter: The browser that asked (a failure is shown there); None: every browser.

        Returns:
            Whether it started (False: one is running).
        """
        with self._lock:
            if self.state.running:
                return False
            self.state = TrainingState(running=True, message="starting…")
            self._t_start = time.monotonic()  # the toast reports the wait from the click to the new model in use
            self.cancel.clear()
            self._curve_key = None
        self._announce()
        self.future = self.executor.submit(self._run, starter)
        return True

    def _announce(self) -> None:
        self.events.emit(EventKind.TRAINING, payload=self.state)

    def _run(self, starter: viser.ClientHandle | None) -> None:
        t0 = self._t_start
        try:
            res = self.ws.retrain(progress=self._progress, cancel=self.cancel)
            with self._lock:
                self.state.result = res
                self.state.fraction = 1.0
                cv = (res.metrics.get("cv") or {}).get("rmse_deg")
                self.state.message = f"model v{res.version} ready" + (f": CV RMSE {cv:.1f}°" if cv is not None else "")
            self.events.emit(EventKind.MODEL)
            self.notifier.notify(
                f"Model v{res.version} trained",
                self.state.message + f" ({res.n_labels} labels, {time.monotonic() - t0:.1f} s)",
                color="green",
                broadcast=True,
            )
        except Exception as err:  # noqa: BLE001 - any failure is a notification, never a crash
            from cpd_viewer.model import TrainingCancelled

            msg = (
                "cancelled"
                if isinstance(err, TrainingCancelled)
                else (str(err).splitlines()[0] if str(err) else type(err).__name__)
            )
            if not isinstance(err, TrainingCancelled):
                log.exception("retrain failed")
            with self._lock:
                self.state.error = msg
                self.state.message = f"retrain failed: {msg}"
            self.notifier.notify(
                "Retrain failed" if msg != "cancelled" else "Retrain cancelled",
                msg,
                color="red",
                client=starter,
                broadcast=starter is None,
            )
        finally:
            with self._lock:
                self.state.running = False
            self._announce()

    def _progress(self, p: Progress) -> None:
        with self._lock:
            st = self.state
            st.fraction = p.fraction
            st.message = p.message
            info = p.info
            if info is not None:
                key = (p.phase, p.message, info.member)
                if key != self._curve_key:
                    self._curve_key = key
                    st.epochs, st.train_rmse, st.val_rmse = [], [], []
                    st.curve_label = f"{p.message}, net {info.member + 1}/{info.n_members}"
                st.epochs.append(float(info.epoch))
                st.train_rmse.append(float(info.train_rmse_deg))
                v = info.val_rmse_deg
                st.val_rmse.append(float(v) if v is not None and np.isfinite(v) else float(info.train_rmse_deg))
            now = time.monotonic()
            if now - self._last_push < self._min_interval and p.phase != "done":
                return
            self._last_push = now
        self._announce()

    def shutdown(self) -> None:
        """Ask a running retrain to stop and let the executor go (does not wait)."""
        self.cancel.set()
        self.executor.shutdown(wait=False, cancel_futures=True)
