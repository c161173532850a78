"""Who may use the app, and under which name: access tokens and the sign-in prompt.

viser 1.1.1 has no authentication and does not tell the server the page URL a browser opened.
So each browser must pass a sign-in step before anything of its own is built: until then it has
no session, no per-client GUI or scene and no callback that could write (it sees only the
prompt; a notification for "every browser" goes to signed-in browsers only). With a token:

- ``serve`` prints ``http://HOST:PORT/?token=TOKEN``. When that page connects, a small script
  moves the token from the URL into the browser's localStorage (and out of the address bar); the
  server reads it back through viser's localStorage API and compares it in constant time.
- A browser that has no valid token gets a modal asking for it (and for the annotator's name);
  every failed attempt waits a second; after ``MAX_ATTEMPTS`` the prompt is locked until reload.

Tokens may be bound to an annotator (``--token NAME=TOKEN``): that browser's labels are then
stored under NAME and the name cannot be edited. Without a bound name the annotator is asked
for (or taken from ``--annotator`` or the name this browser gave last time), never the OS user.
"""

from __future__ import annotations

import contextlib
import hmac
import ipaddress
import logging
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import viser

from cpd_viewer.gui.client_js import run_js, url_param_to_storage_js
from cpd_viewer.gui.tabs.label import ANNOTATOR_KEY

log = logging.getLogger(__name__)

TOKEN_KEY = "cpd_viewer.token"
"""Browser localStorage key of the access token."""
TOKEN_PARAM = "token"
"""The URL query parameter ``serve`` prints the token in."""
MAX_ATTEMPTS = 10
FAIL_DELAY_S = 1.0


def is_loopback(host: str) -> bool:
    """Whether ``host`` only accepts connections from this machine (127.0.0.0/8, ::1, localhost)."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def parse_token(spec: str) -> tuple[str, str | None]:
    """``"TOKEN"`` or ``"NAME=TOKEN"`` -> (token, bound annotator or None).

    Raises:
        ValueError: An empty token or name, or a token shorter than 8 characters.
    """
    name, sep, token = spec.partition("=")
    if not sep:
        name, token = "", spec
    name, token = name.strip(), token.strip()
    if sep and not name:
        raise ValueError(f"{spec!r}: the name before '=' is empty")
    if len(token) < 8:
        raise ValueError(f"{spec!r}: an access token needs at least 8 characters")
    return token, (name or None)


@dataclass(frozen=True)
class AccessPolicy:
    """The access tokens the app accepts (none: open, for loopback use).

    Attributes:
        tokens: token -> the annotator it signs in as (None: the browser gives a name).
    """

    tokens: Mapping[str, str | None] = field(default_factory=dict)

    @property
    def required(self) -> bool:
        """Whether a browser needs a token."""
        return bool(self.tokens)

    @classmethod
    def open(cls) -> AccessPolicy:
        """No token needed."""
        return cls({})

    @classmethod
    def from_specs(cls, specs: list[str] | tuple[str, ...]) -> AccessPolicy:
        """From ``--token`` values (``TOKEN`` or ``NAME=TOKEN``)."""
        return cls(dict(parse_token(s) for s in specs))

    @classmethod
    def generated(cls) -> AccessPolicy:
        """One random 128-bit token."""
        return cls({secrets.token_urlsafe(16): None})

    def check(self, token: str | None) -> tuple[bool, str | None]:
        """(valid, bound annotator) for a token a browser presented (constant-time compare)."""
        if not token:
            return False, None
        ok, bound = False, None
        given = token.strip().encode()
        for t, name in self.tokens.items():
            if hmac.compare_digest(given, t.encode()):
                ok, bound = True, name
        return ok, bound


@dataclass(frozen=True)
class Identity:
    """Who a signed-in browser is."""

    annotator: str | None
    fixed: bool = False
    """The name comes from the token and cannot be changed in the browser."""


class SignIn:
    """The sign-in step of one browser; ``on_pass(identity)`` builds its session.

    Args:
        client: The browser.
        policy: Tokens accepted.
        annotator: The command line's annotator name (None: asked for).
        on_pass: Called once, from a worker thread, when the browser is signed in.
        storage_timeout_s: How long to wait for the browser's localStorage answers.
    """

    def __init__(
        self,
        client: viser.ClientHandle,
        policy: AccessPolicy,
        annotator: str | None,
        on_pass: Callable[[Identity], None],
        *,
        storage_timeout_s: float = 3.0,
    ) -> None:
        self.client = client
        self.policy = policy
        self.annotator = annotator
        self.on_pass = on_pass
        self.storage_timeout_s = storage_timeout_s
        self.attempts = 0
        self.passed = False
        self.closed = False
        self._lock = threading.Lock()
        self._modal: Any = None  # viser GuiModalHandle

    def start(self) -> None:
        """Pass at once when nothing needs asking, else ask (storage reads happen in a thread)."""
        if not self.policy.required and self.annotator:
            self._pass(Identity(self.annotator))
            return
        threading.Thread(target=self._recall, name=f"cpd-signin-{self.client.client_id}", daemon=True).start()

    def _get(self, key: str) -> str | None:
        try:
            return self.client.local_storage.get_item(key, timeout=self.storage_timeout_s)
        except Exception:  # noqa: BLE001 - storage blocked, tab gone, a client that never answers
            return None

    def _recall(self) -> None:
        token_ok, bound = not self.policy.required, None
        if self.policy.required:
            run_js(self.client, url_param_to_storage_js(TOKEN_PARAM, TOKEN_KEY))
            token_ok, bound = self.policy.check(self._get(TOKEN_KEY))
        name = bound or self.annotator or (self._get(ANNOTATOR_KEY) or "").strip() or None
        if self.closed:
            return
        if token_ok and name:
            self._pass(Identity(name, fixed=bound is not None))
        else:
            self._ask(need_token=not token_ok, name=name)

    def _ask(self, *, need_token: bool, name: str | None) -> None:
        g = self.client.gui
        with g.add_modal("Sign in to cpd_viewer") as modal:
            self._modal = modal
            intro = (
                "This app is protected: enter the access token printed by `cpd-viewer serve`, "
                "and your name (stored with every label)."
                if need_token
                else "Who is labelling? Your name is stored with every label and flag."
            )
            g.add_markdown(intro)
            token_text = g.add_text("Access token", "") if need_token else None
            name_text = g.add_text("Your name", name or "")
            msg = g.add_markdown("")
            button = g.add_button("Start", color="green", icon=viser.Icon.LOGIN)

        def submit(_event: object) -> None:
            with self._lock:
                if self.passed or self.attempts >= MAX_ATTEMPTS:
                    return
                bound = None
                if token_text is not None:
                    ok, bound = self.policy.check(token_text.value)
                    if not ok:
                        self.attempts += 1
                        time.sleep(FAIL_DELAY_S)
                        if self.attempts >= MAX_ATTEMPTS:
                            button.disabled = True
                            msg.content = "✗ **Too many attempts.** Reload the page to try again."
                        else:
                            msg.content = "✗ **That access token is not valid.**"
                        return
                who = bound or (name_text.value or "").strip()
                if not who:
                    msg.content = "✗ **Type your name** (it is stored with every label)."
                    return
                if token_text is not None:
                    with contextlib.suppress(Exception):
                        self.client.local_storage.set_item(TOKEN_KEY, token_text.value.strip())
                with contextlib.suppress(Exception):
                    self.client.local_storage.set_item(ANNOTATOR_KEY, who)
            modal.close()
            self._pass(Identity(who, fixed=bound is not None))

        button.on_click(submit)

    def _pass(self, identity: Identity) -> None:
        with self._lock:
            if self.passed or self.closed:
                return
            self.passed = True
        self.on_pass(identity)

    def close(self) -> None:
        """The browser went away before (or after) signing in."""
        self.closed = True


__all__ = [
    "AccessPolicy",
    "Identity",
    "MAX_ATTEMPTS",
    "SignIn",
    "TOKEN_KEY",
    "TOKEN_PARAM",
    "is_loopback",
    "parse_token",
]
