"""Files the app hands to the browser: screenshots, static scenes (.viser / HTML)."""

from __future__ import annotations

import contextlib
import io
from typing import TYPE_CHECKING

import numpy as np
import viser

from cpd_viewer.gui.draw import DrawContext, draw, world_from_scan
from cpd_viewer.types import Transform

if TYPE_CHECKING:
    from cpd_viewer.pipeline import PipelineResult
    from cpd_viewer.scan import Scan


BACKGROUND_RGB = (255, 255, 255)
"""The viewer's background: what transparent pixels of a browser render are shown on."""


def png_bytes(image: np.ndarray, background: tuple[int, int, int] = BACKGROUND_RGB) -> bytes:
    """Encode an (H, W, 3) or (H, W, 4) uint8 image as PNG; RGBA is composited over ``background``
    (a browser render's background is transparent, which most viewers show black)."""
    from PIL import Image  # pillow: a matplotlib dependency

    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 4:
        alpha = img[..., 3:4].astype(np.float32) / 255.0
        rgb = img[..., :3].astype(np.float32) * alpha + np.asarray(background, np.float32) * (1.0 - alpha)
        img = np.clip(np.rint(rgb), 0, 255)
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img[..., :3], dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def static_scene(
    scan: Scan | None,
    result: PipelineResult | None,
    T_scan_template_nominal: Transform,
    *,
    visible: dict[str, bool],
    budget: int = 300_000,
    camera: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[bytes, str]:
    """The scan and its stage layers as a ``.viser`` recording and a self-contained HTML page.

    Drawn on a throwaway local server (per-client scenes are not in the main server's recorder);
    layers hidden in the app are left out. GUI panels are not part of a static scene.

    Returns:
        (.viser bytes, HTML text).
    """
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink):  # viser prints a banner even with verbose=False
        tmp = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        tmp.scene.set_up_direction("+z")
        if camera is not None:
            tmp.initial_camera.position = camera[0]
            tmp.initial_camera.look_at = camera[1]
        T = world_from_scan(T_scan_template_nominal)
        import viser.transforms as vtf

        se3 = vtf.SE3.from_matrix(T)
        tmp.scene.add_frame("/scan", show_axes=False, wxyz=se3.rotation().wxyz, position=se3.translation())
        ctx = DrawContext(tmp.scene, budget=budget)
        if scan is not None and visible.get("raw", True):
            draw(scan, ctx)
        if result is not None:
            draw(result, ctx)
        for key, on in visible.items():
            if not on:
                with contextlib.suppress(Exception):
                    tmp.scene.remove_by_name(f"/scan/{key}")
        ser = tmp.get_scene_serializer()
        data = ser.serialize()
        html = tmp.get_scene_serializer().as_html()
    finally:
        with contextlib.redirect_stdout(sink):
            tmp.stop()
    return data, html
