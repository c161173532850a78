"""A fake viser browser: a websocket client speaking viser 1.1.1's wire format (private API).

It connects, sends a camera message (a client counts as connected on its first one, and then
``on_client_connect`` runs), decodes every frame the server sends, keeps the GUI elements by uuid
(label in ``props["label"]``), the commands and the scene nodes by name, and can act like a user:
set a GUI value, click a button, trigger a hotkey command, click in the scene. Callbacks then get
a real ``ClientHandle``, so the per-client code paths run. See ../shared/notes/viser.md section 6.
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any

import msgspec
import numpy as np
import viser
import zstandard
from viser import _messages as vm
from websockets.sync.client import connect


def decode_frame(raw: bytes) -> list[dict[str, Any]]:
    """One server frame -> message dicts (binary placeholders resolved to numpy arrays)."""
    n_inner = int.from_bytes(raw[0:8], "little")
    n_comp = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + n_comp], max_output_size=n_inner)
    payload = msgspec.msgpack.decode(inner)
    offset = 16 + n_comp
    buffers = []
    for length in payload.get("binaryBufferLengths", ()):
        offset += (8 - offset % 8) % 8
        buffers.append(raw[offset : offset + length])
        offset += length

    def resolve(v: Any) -> Any:
        if isinstance(v, dict):
            if "__binary_index" in v and "dtype" in v:
                return np.frombuffer(buffers[v["__binary_index"]], dtype=np.dtype(v["dtype"]))
            return {k: resolve(x) for k, x in v.items()}
        if isinstance(v, list):
            return [resolve(x) for x in v]
        return v

    return [resolve(m) for m in payload["messages"]]


class FakeClient:
    """Connect to ``ws://127.0.0.1:port`` and mirror the server's GUI and scene state."""

    def __init__(
        self,
        port: int,
        *,
        width: int = 1280,
        height: int = 800,
        storage: dict[str, str] | None = None,
        answer_storage: bool = True,
    ) -> None:
        self.storage: dict[str, str] = dict(storage or {})
        """The browser's localStorage as viser's API sees it (keys without viser's prefix)."""
        self.answer_storage = answer_storage
        self.modals: dict[str, dict[str, Any]] = {}
        """Open modals by uuid (title in ``["title"]``)."""
        self.scripts: list[str] = []
        """Javascript sources the server asked this browser to run (never run here)."""
        self.acks: list[dict[str, Any]] = []
        """Upload part acknowledgements."""
        self.ws = connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
            open_timeout=10,
        )
        self.gui: dict[str, dict[str, Any]] = {}
        self.commands: dict[str, dict[str, Any]] = {}
        self.scene: dict[str, dict[str, Any]] = {}
        self.scene_updates: dict[str, int] = {}
        """Scene messages received per node name (creations and updates)."""
        self.notifications: list[dict[str, Any]] = []
        self.downloads: list[str] = []
        self.download_meta: list[dict[str, Any]] = []
        self.removed_notifications: list[str] = []
        self._reply: list[vm.Message] = []
        self._lock = threading.RLock()
        self._closed = False
        self._thread = threading.Thread(target=self._recv_loop, daemon=True)
        self._thread.start()
        self.send(
            vm.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(60.0, -190.0, 210.0),
                fov=1.0,
                near=1.0,
                far=5000.0,
                image_height=height,
                image_width=width,
                look_at=(0.0, 0.0, 0.0),
                up_direction=(0.0, 0.0, 1.0),
            )
        )

    # -- receiving -------------------------------------------------------------------------
    def _recv_loop(self) -> None:
        while not self._closed:
            try:
                raw = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            if isinstance(raw, str):
                continue
            for m in decode_frame(raw):
                self._apply(m)
            while self._reply:
                self.send(self._reply.pop(0))

    def _apply(self, m: dict[str, Any]) -> None:
        t = m.get("type", "")
        with self._lock:
            if t == "GuiUpdateMessage":
                el = self.gui.get(m["uuid"])
                if el is not None:
                    for k, v in m["updates"].items():
                        if k == "value":
                            el["value"] = v
                        else:
                            el.setdefault("props", {})[k] = v
            elif t == "GuiRemoveMessage":
                self.gui.pop(m["uuid"], None)
            elif t == "RegisterCommandMessage":
                self.commands[m["uuid"]] = m
            elif t == "RemoveCommandMessage":
                self.commands.pop(m["uuid"], None)
            elif t == "RemoveSceneNodeMessage":
                self.scene.pop(m["name"], None)
            elif t == "RemoveNotificationMessage":
                self.removed_notifications.append(m["uuid"])
            elif t == "NotificationMessage" or t.startswith("Notification"):
                if "props" in m:
                    self.notifications.append(m)
            elif t == "FileTransferStartDownload":
                self.downloads.append(m["filename"])
                self.download_meta.append(m)
            elif t == "LocalStorageSetItemMessage":
                self.storage[m["key"]] = m["value"]
            elif t == "LocalStorageGetItemRequestMessage":
                if self.answer_storage:
                    self._reply.append(
                        vm.LocalStorageGetItemResponseMessage(
                            value=self.storage.get(m["key"]), error=None, request_uuid=m["request_uuid"]
                        )
                    )
            elif t == "GuiModalMessage":
                self.modals[m["uuid"]] = m
            elif t == "GuiCloseModalMessage":
                self.modals.pop(m["uuid"], None)
            elif t == "RunJavascriptMessage":
                self.scripts.append(m["source"])
            elif t == "FileTransferPartAck":
                self.acks.append(m)
            elif "uuid" in m and "props" in m and "container_uuid" in m:
                self.gui[m["uuid"]] = m
            elif "name" in m and "props" in m:
                self.scene[m["name"]] = m
                self.scene_updates[m["name"]] = self.scene_updates.get(m["name"], 0) + 1
            elif t == "SetSceneNodeVisibilityMessage" or ("name" in m and "visible" in m):
                node = self.scene.get(m.get("name", ""))
                if node is not None:
                    node["visible"] = m.get("visible")

    # -- sending ---------------------------------------------------------------------------
    def send(self, msg: vm.Message) -> None:
        self.ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    def close(self) -> None:
        self._closed = True
        with contextlib.suppress(Exception):
            self.ws.close()

    # -- queries and actions -----------------------------------------------------------------
    def wait_for(self, pred, timeout: float = 20.0, what: str = "condition", poll: float = 0.05) -> Any:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            with self._lock:
                try:
                    out = pred()
                except (KeyError, StopIteration, IndexError):
                    out = None
            if out:
                return out
            time.sleep(poll)
        raise TimeoutError(f"fake client: timed out waiting for {what}")

    def element(self, label: str, *, timeout: float = 20.0) -> dict[str, Any]:
        """The GUI element with this label (the last created one)."""

        def find():
            hits = [e for e in self.gui.values() if e.get("props", {}).get("label") == label]
            return hits[-1] if hits else None

        return self.wait_for(find, timeout, f"GUI element {label!r}")

    def markdown_containing(self, text: str, timeout: float = 20.0) -> str:
        def find():
            for e in self.gui.values():
                props = e.get("props", {})
                for key in ("_markdown", "content", "_html", "html"):
                    c = props.get(key)
                    if isinstance(c, str) and text in c:
                        return c
            return None

        return self.wait_for(find, timeout, f"markdown containing {text!r}")

    def set_value(self, label: str, value: Any) -> None:
        el = self.element(label)
        self.send(vm.GuiUpdateMessage(el["uuid"], {"value": value}))

    def click(self, label: str) -> None:
        self.set_value(label, True)

    def trigger(self, command_label: str) -> None:
        uuid = self.wait_for(
            lambda: next(u for u, c in self.commands.items() if c["props"]["label"] == command_label),
            10,
            f"command {command_label!r}",
        )
        self.send(vm.CommandTriggerMessage(uuid))

    def upload(
        self,
        label: str,
        filename: str,
        content: bytes,
        *,
        declared_size: int | None = None,
        part_size: int = 512 * 1024,
    ) -> str:
        """Upload a file through the upload button ``label`` as viser's browser does; returns the transfer id."""
        import uuid as _uuid

        el = self.element(label)
        transfer = str(_uuid.uuid4())
        parts = [content[i : i + part_size] for i in range(0, len(content), part_size)]
        self.send(
            vm.FileTransferStartUpload(
                source_component_uuid=el["uuid"],
                transfer_uuid=transfer,
                filename=filename,
                mime_type="application/octet-stream",
                part_count=len(parts),
                size_bytes=len(content) if declared_size is None else declared_size,
            )
        )
        for i, part in enumerate(parts):
            self.send(
                vm.FileTransferPart(
                    source_component_uuid=el["uuid"], transfer_uuid=transfer, part_index=i, content=part
                )
            )
        return transfer

    def notification(self, uuid: str) -> dict[str, Any] | None:
        """The latest show/update message of notification ``uuid``."""
        with self._lock:
            hits = [n for n in self.notifications if n.get("uuid") == uuid]
        return hits[-1] if hits else None

    def scene_click(self, origin, direction) -> None:
        self.send(
            vm.ScenePointerMessage(
                event_type="click",
                ray_origin=tuple(map(float, origin)),
                ray_direction=tuple(map(float, direction)),
                screen_pos=((0.5, 0.5),),
                modifier=None,
            )
        )
