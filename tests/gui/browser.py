"""Real-browser helpers: Debian chromium driven by playwright (never `playwright install`).

The ``browser`` fixture (conftest.py) skips where chromium or playwright is missing.
"""

from __future__ import annotations

import io
import shutil
import time

import numpy as np

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
JS_HAS_NODE = "(n) => { const m = window.__viserMutable; return !!(m && m.nodeRefFromName && m.nodeRefFromName[n]); }"
CANVAS = "canvas[data-engine^='three.js']"


def wait_until(pred, timeout=30.0, what="condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out: {what}")


def row(pg, label):
    return pg.locator(
        f"xpath=//label[normalize-space()='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
    )


def coloured_pixels(png: bytes, rgb, tol=40) -> int:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(img - np.array(rgb)).max(axis=2) < tol).sum())


def open_page(browser, port: int, query: str = "", *, viewport=(1400, 900)):
    """A new tab on the app, connected (the caller closes ``page.context``)."""
    ctx = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]}, accept_downloads=True)
    pg = ctx.new_page()
    pg.goto(f"http://127.0.0.1:{port}/{query}")
    pg.wait_for_selector(CANVAS, timeout=30_000)
    pg.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=30_000)
    return pg


def notices(pg) -> list[str]:
    """The texts of the notifications on screen."""
    return pg.locator(".mantine-Notification-root").all_inner_texts()
