"""The few things the app asks of viser's browser client beyond its public API (viser 1.1.1).

viser's client runs ``RunJavascriptMessage`` sources (it ships plotly.js that way) and prefixes
the keys of its localStorage API with ``viser-user:``. Both are private details of the pinned
viser version; this module is the only place that relies on them. Every script is idempotent
and guarded, so sending it twice (a reconnect) does no harm.
"""

from __future__ import annotations

import json
import logging
import re

import viser
from viser import _messages as vm

log = logging.getLogger(__name__)

STORAGE_PREFIX = "viser-user:"
"""What viser's client puts before the keys of ``client.local_storage``."""
RENDERER_KEY = "cpd_viewer.renderer"
"""``client.local_storage`` key under which ``renderer_probe_js`` leaves the browser's WebGL renderer."""
SOFTWARE_RENDERER = re.compile(r"swiftshader|llvmpipe|softpipe|lavapipe|software|basic render driver", re.I)
"""WebGL renderers that draw on the CPU (no GPU, a VM, a remote desktop): each frame costs
hundreds of milliseconds for a few hundred thousand points."""


def run_js(client: viser.ClientHandle, source: str) -> None:
    """Run ``source`` in the browser of ``client`` (best effort: a closed tab is ignored)."""
    try:
        client._websock_connection.queue_message(vm.RunJavascriptMessage(source=source))  # noqa: SLF001
    except Exception:  # noqa: BLE001 - the tab went away
        log.debug("run_js: client %s gone", client.client_id)


def url_param_to_storage_js(param: str, key: str) -> str:
    """A script that moves ``?param=value`` from the page URL into ``client.local_storage[key]``
    and removes it from the address bar (it is not left on screen or in the history)."""
    return f"""(() => {{ try {{
  const q = new URLSearchParams(window.location.search);
  const v = q.get({json.dumps(param)});
  if (v === null) return;
  window.localStorage.setItem({json.dumps(STORAGE_PREFIX + key)}, v);
  q.delete({json.dumps(param)});
  const rest = q.toString();
  window.history.replaceState(null, document.title, window.location.pathname + (rest ? "?" + rest : ""));
}} catch (e) {{ console.warn("cpd_viewer:", e); }} }})();"""


def renderer_probe_js(key: str = RENDERER_KEY) -> str:
    """A script that writes the browser's WebGL renderer name (unmasked where the browser allows)
    into ``client.local_storage[key]`` ('none' without WebGL)."""
    return f"""(() => {{ try {{
  const c = document.createElement("canvas");
  const gl = c.getContext("webgl2") || c.getContext("webgl");
  let name = "none";
  if (gl) {{
    const ext = gl.getExtension("WEBGL_debug_renderer_info");
    name = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    const lose = gl.getExtension("WEBGL_lose_context");
    if (lose) lose.loseContext();
  }}
  window.localStorage.setItem({json.dumps(STORAGE_PREFIX + key)}, name);
}} catch (e) {{ console.warn("cpd_viewer:", e); }} }})();"""


def software_renderer(name: str | None) -> str | None:
    """The CPU rasteriser a WebGL renderer name (``renderer_probe_js``) names (``SwiftShader``,
    ``llvmpipe``, ...), or None for a GPU."""
    found = SOFTWARE_RENDERER.search(name or "")
    return None if found is None else found.group(0)


def is_software_renderer(name: str | None) -> bool:
    """Whether a WebGL renderer name is a CPU rasteriser (``software_renderer``)."""
    return software_renderer(name) is not None


def keyboard_js(enter_buttons: dict[str, str]) -> str:
    """A script for the page's keyboard:

    - Arrow, Page and Home/End keys on a focused slider move only the slider: viser's camera
      controls listen on ``document`` and skip form elements but not sliders, so the key is
      stopped on ``document.body`` before it gets there.
    - Enter in a text box whose label is a key of ``enter_buttons`` clicks the button with that
      label (after the box's value has gone to the server).
    """
    return f"""(() => {{ if (window.__cpdKeyboard) return; window.__cpdKeyboard = true;
  const ENTER = {json.dumps(enter_buttons)};
  const SLIDER_KEYS = new Set(["ArrowLeft", "ArrowRight", "ArrowUp", "ArrowDown", "PageUp", "PageDown", "Home", "End"]);
  document.body.addEventListener("keydown", (e) => {{
    const t = e.target;
    if (SLIDER_KEYS.has(e.key) && t && t.closest && t.closest('[role="slider"]')) e.stopPropagation();
  }});
  const labelOf = (el) => {{
    for (let n = el.parentElement; n; n = n.parentElement) {{
      const lab = n.querySelector && n.querySelector("label");
      if (lab) return lab.textContent.trim();
    }}
    return null;
  }};
  document.addEventListener("keydown", (e) => {{
    if (e.key !== "Enter" || e.isComposing) return;
    const t = e.target;
    if (!t || t.tagName !== "INPUT") return;
    const button = ENTER[labelOf(t)];
    if (!button) return;
    e.preventDefault();
    t.blur();
    setTimeout(() => {{
      const b = Array.from(document.querySelectorAll("button")).find((x) => x.textContent.trim() === button);
      if (b) b.click();
    }}, 250);
  }}, true);
}})();"""


__all__ = [
    "RENDERER_KEY",
    "SOFTWARE_RENDERER",
    "STORAGE_PREFIX",
    "is_software_renderer",
    "keyboard_js",
    "renderer_probe_js",
    "run_js",
    "software_renderer",
    "url_param_to_storage_js",
]
