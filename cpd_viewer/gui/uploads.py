"""Browser uploads: names that cannot escape the workspace, a size limit, a scan-count limit.

viser 1.1.1 buffers an upload's 512 KiB parts in memory and calls ``on_upload`` with the whole
file; it has no size limit. ``UploadGuard`` adds one before the parts arrive: it listens for the
``FileTransferStartUpload`` message (which declares the file's size) next to viser's own handler,
and for a file over the limit drops viser's transfer state, so the parts that follow are
discarded as they come instead of being kept. The browser's own upload toast is then replaced by
one message naming the user's file and the reason (viser's own "uploaded successfully" toast
is closed). This uses viser's private message layer
(pinned ``viser==1.1.1``; ``../shared/notes/viser.md``); everything else here is plain Python.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import PurePosixPath, PureWindowsPath
from typing import Any

import viser
from viser import _messages as vm

log = logging.getLogger(__name__)

MiB = 1024 * 1024


@dataclass(frozen=True)
class UploadLimits:
    """What the app accepts from a browser.

    Attributes:
        max_bytes: Largest file accepted (bytes).
        max_scans: Uploads are refused once the workspace holds this many scans.
    """

    max_bytes: int = 512 * MiB
    max_scans: int = 20_000

    def __post_init__(self) -> None:
        if self.max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1, got {self.max_bytes}")
        if self.max_scans < 1:
            raise ValueError(f"max_scans must be >= 1, got {self.max_scans}")


class UploadRefused(ValueError):
    """An upload the app does not accept; the message names the user's file and the reason."""


def _size(n: int) -> str:
    return f"{n / MiB:.1f} MB" if n >= MiB else f"{n / 1024:.0f} KB" if n >= 1024 else f"{n} bytes"


def safe_upload_name(name: str) -> str:
    """The file name part of a browser-supplied name, safe to create inside the workspace.

    Directory parts (``../``, ``/abs/``, ``C:\\``) are dropped, characters other than letters,
    digits, ``._-`` become ``_``, and a leading dot is removed (no hidden or ``..`` names).

    Raises:
        UploadRefused: The name holds a NUL byte or has no usable characters.
    """
    if "\x00" in name:
        shown = name.replace("\x00", "\\0")
        raise UploadRefused(f"{shown}: a file name cannot contain a NUL byte")
    base = PureWindowsPath(PurePosixPath(name.replace("\\", "/")).name).name
    clean = re.sub(r"[^A-Za-z0-9._-]+", "_", base).lstrip(".")
    if not clean.strip("_"):
        raise UploadRefused(f"{name!r}: not a usable file name")
    return clean[:200]


def check_upload(name: str, size: int, n_scans: int, limits: UploadLimits) -> None:
    """Refuse an upload before it is read.

    Args:
        name: The file name as the browser sent it.
        size: Its size in bytes.
        n_scans: Scans already in the workspace.
        limits: The app's limits.

    Raises:
        UploadRefused: Too big, too many scans, or a name that cannot be used.
    """
    safe_upload_name(name)
    if size > limits.max_bytes:
        raise UploadRefused(f"{name}: {_size(size)} is over the upload limit of {_size(limits.max_bytes)}")
    if n_scans >= limits.max_scans:
        raise UploadRefused(f"{name}: the workspace already holds {n_scans} scans, the most uploads may fill it to")


def user_message(text: str, user_name: str, stored_name: str) -> str:
    """``text`` with every server path ending in ``stored_name`` replaced by the user's file name."""
    if not text:
        return text
    pattern = r"(?:(?:[A-Za-z]:)?[^\s:'\"]*[/\\])?" + re.escape(stored_name)
    return re.sub(pattern, lambda m: user_name, text)


class UploadGuard:
    """Refuses oversized uploads at their first message and keeps each transfer's toast id.

    Args:
        limits: The limits.
        n_scans: Returns the workspace's scan count now.
        on_refused: Called with (client id, message) of each refusal: the app shows it.
    """

    def __init__(
        self, limits: UploadLimits, n_scans: Callable[[], int], on_refused: Callable[[int, str], None] | None = None
    ) -> None:
        self.limits = limits
        self._n_scans = n_scans
        self._on_refused = on_refused
        self._lock = threading.Lock()
        self._toast: dict[tuple[int, str], str] = {}

    def attach(self, gui: viser.GuiApi, connection: Any, client: viser.ClientHandle | None) -> None:
        """Listen for uploads to ``gui`` arriving on ``connection`` (a client's or the server's)."""

        def on_start(client_id: int, msg: vm.FileTransferStartUpload) -> None:
            self._start(gui, connection, client_id, msg)

        connection.register_handler(vm.FileTransferStartUpload, on_start)

    def toast_id(self, client_id: int, filename: str) -> str | None:
        """The browser's notification id of the latest upload of ``filename`` by that client."""
        with self._lock:
            return self._toast.get((client_id, filename))

    def _start(self, gui: viser.GuiApi, connection: Any, client_id: int, msg: vm.FileTransferStartUpload) -> None:
        toast = "upload-" + msg.transfer_uuid  # the id viser's client gives its upload notification
        with self._lock:
            self._toast[(client_id, msg.filename)] = toast
            del_keys = list(self._toast)[:-200]
            for k in del_keys:
                self._toast.pop(k, None)
        try:
            check_upload(msg.filename, int(msg.size_bytes), self._n_scans(), self.limits)
        except UploadRefused as err:
            states = getattr(gui, "_current_file_upload_states", {})
            states.pop(msg.transfer_uuid, None)  # the parts that follow are dropped as they arrive
            # Let the browser's upload button go (it waits for the bytes to be acknowledged) ...
            connection.queue_message(
                vm.FileTransferPartAck(
                    source_component_uuid=msg.source_component_uuid,
                    transfer_uuid=msg.transfer_uuid,
                    transferred_bytes=int(msg.size_bytes),
                    total_bytes=int(msg.size_bytes),
                )
            )
            # ... then close its toast (after the browser has drawn "done") and say why, once.
            hide_toast(connection, toast, delay_s=0.3)
            if self._on_refused is not None:
                self._on_refused(client_id, str(err))
        except Exception:  # noqa: BLE001 - the guard must never break viser's handler chain
            log.exception("upload guard failed")


def hide_toast(connection: Any, toast: str, *, delay_s: float = 0.0) -> None:
    """Close the browser notification ``toast`` (viser's own upload toast), after ``delay_s``."""

    def go() -> None:
        with contextlib.suppress(Exception):  # the tab went away
            connection.queue_message(vm.RemoveNotificationMessage(toast))

    if delay_s <= 0:
        go()
        return
    t = threading.Timer(delay_s, go)
    t.daemon = True
    t.start()


__all__ = [
    "MiB",
    "UploadGuard",
    "UploadLimits",
    "UploadRefused",
    "check_upload",
    "hide_toast",
    "safe_upload_name",
    "user_message",
]
