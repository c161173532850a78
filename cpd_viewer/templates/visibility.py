"""What the nominal camera and its projector can see of a fastener's parts (ray casting, no file I/O).

A template's part points must hold what a scan can contain: registration counts every template
point, so a point the camera cannot see (a wall at grazing incidence, a face behind the clip, a
projector shadow) lowers the fitness of every scan -- raw CAD samples gave fitness 0.34.

The parts' meshes are ray cast exactly as the synthetic scanner makes a scan
(``synth.camera.render``, Open3D's ``RaycastingScene``), noise-free, from the nominal pose: one
ray per pixel gives the first surface the camera sees past every other part (the clip, the
rail, ...), a second ray from that point towards the projector keeps it only if the projector
lights it too, and surfaces seen (by either) at more than ``MAX_INCIDENCE_DEG`` are dropped.
A finer pixel grid than the real camera's (``scale``) samples the surfaces densely and evenly;
the points of each part are then thinned to the template's spacing (a centroid per voxel, as
the synthetic WJ-8 template's are).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
import trimesh

from cpd_viewer.types import Points, Transform, invert_transform, transform_points

MAX_INCIDENCE_DEG = 70.0
"""Surfaces seen at a steeper incidence drop out of real scans (the synthetic scanner's dropout
starts here): template points are kept only below it, at the camera and at the projector."""

RENDER_LABELS: dict[str, str] = {
    "bolt": "bolt",
    "washer": "washer",
    "base_plate": "base_plate",
    "insulation_block": "insulation_block",
    "rail": "rail",
    "clip": "rod",
    "other": "slab",
}
"""CAD part -> the renderer's label it is cast with (``synth.geometry.PARTS``)."""


@dataclass(frozen=True)
class VisibleSurface:
    """The visible, lit surface points of one part (template frame, mm)."""

    points: Points
    normals: npt.NDArray[np.float64]
    """(N, 3) unit normals, towards the camera."""


def visible_surfaces(
    parts: dict[str, list[trimesh.Trimesh]],
    scanner,
    T_scan_template: Transform,
    *,
    scale: float = 1.0,
    max_incidence_deg: float = MAX_INCIDENCE_DEG,
) -> tuple[dict[str, VisibleSurface], dict[str, int]]:
    """The points of each part that the camera sees and the projector lights, at the nominal pose.

    Args:
        parts: CAD part name (``RENDER_LABELS``) -> its meshes (template frame, mm).
        scanner: The camera and projector (``synth.ScannerConfig``; its optics, standoff and
            projector baseline count, its noise and artefacts do not).
        T_scan_template: (4, 4) the nominal pose of the template frame in the camera frame.
        scale: Pixel grid of the ray cast relative to the camera's 1280 x 1024 (1: 0.24 mm
            pixels at 600 mm, about four per 0.5 mm voxel).
        max_incidence_deg: Steeper surfaces (at the camera or the projector) are dropped.

    Returns:
        (part name -> its visible surface, the renderer's pixel counts: hit, shadowed, dropped).
    """
    from cpd_viewer.synth.camera import render
    from cpd_viewer.synth.config import ScannerConfig
    from cpd_viewer.synth.geometry import PART_ID

    unknown = sorted(set(parts) - set(RENDER_LABELS))
    if unknown:
        raise ValueError(f"unknown part(s) {', '.join(unknown)} (known: {', '.join(RENDER_LABELS)})")
    cam = replace(
        ScannerConfig.ideal(scale),
        width_px=scanner.width_px,
        height_px=scanner.height_px,
        focal_px=scanner.focal_px,
        standoff_mm=scanner.standoff_mm,
        projector_baseline_mm=scanner.projector_baseline_mm,
        dropout_start_deg=max_incidence_deg,
        dropout_full_deg=max_incidence_deg + 1e-6,
    )
    meshes: dict[str, list[trimesh.Trimesh]] = {}
    for name, ms in parts.items():
        meshes.setdefault(RENDER_LABELS[name], []).extend(ms)
    res = render(meshes, np.asarray(T_scan_template, float), cam, np.random.default_rng(0))
    lab = res.labels.reshape(-1)
    ok = lab > 0
    T_ts = invert_transform(np.asarray(T_scan_template, float))
    p = transform_points(T_ts, res.true_points.reshape(-1, 3)[ok].astype(np.float64))
    n = res.normals.reshape(-1, 3)[ok].astype(np.float64) @ T_ts[:3, :3].T
    lab = lab[ok]
    out = {}
    for name in parts:
        sel = lab == PART_ID[RENDER_LABELS[name]]
        out[name] = VisibleSurface(p[sel], n[sel])
    return out, {k: int(v) for k, v in res.stats.items() if k in ("pixels", "hit", "shadowed", "dropped", "valid")}


__all__ = ["MAX_INCIDENCE_DEG", "RENDER_LABELS", "VisibleSurface", "visible_surfaces"]
