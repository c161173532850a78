"""Template part point sets from the synthetic geometry: what the camera sees of each part.

The nominal fastener (no variation) at theta = 0 is rendered at the nominal pose by the noise-free
camera with the scanner's projector (so the template has the projector shadows every scan has: a
template without them pulls point-to-point ICP ~1.4 mm towards the shadowed side), keeping only
surfaces seen at an
incidence below ``MAX_INCIDENCE_DEG`` (what every real scan has: steeper walls drop out), and the
points of each part -- known exactly from the renderer's per-pixel labels -- are taken to the
template frame and thinned to an even spacing (centroid per voxel).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cpd_viewer.synth.config import FastenerConfig, ScannerConfig
from cpd_viewer.synth.geometry import PART_ID
from cpd_viewer.synth.scanner import make_fastener, nominal_T_scan_template, scan_fastener
from cpd_viewer.types import Points, invert_transform, transform_points

TEMPLATE_PARTS: dict[str, tuple[str, ...]] = {
    "bolt": ("bolt", "washer"),
    "base_plate": ("base_plate",),
    "insulation_block": ("insulation_block",),
}
"""Template part -> renderer labels it is made of."""

MAX_INCIDENCE_DEG = 70.0
"""Template surfaces are those the camera sees at less than this incidence (where the scanner's
dropout begins): the bolt top, washer top, plate top and block top, not their grazing walls."""

DEFAULT_VOXEL_MM: dict[str, float] = {"bolt": 0.5, "base_plate": 1.5, "insulation_block": 0.5}
"""Point spacing of each part (mm): 0.5 mm on the bolt and block; the large plate at 1.5 mm keeps
it at a few thousand points."""


def voxel_centroids(points: Points, voxel_mm: float) -> Points:
    """Centroid of the points in each ``voxel_mm`` voxel (voxels centred on multiples of
    ``voxel_mm``), in voxel-key order (deterministic)."""
    if len(points) == 0 or voxel_mm <= 0:
        return np.asarray(points, float).copy()
    # Grid offset by half a voxel: the flat tops (z = 0, 20) sit mid-voxel, not on a boundary where
    # float32 hit noise would split them into two layers.
    q = np.floor(points / voxel_mm + 0.5).astype(np.int64)
    _, inv, counts = np.unique(q, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    out = np.empty((len(counts), 3))
    for d in range(3):
        out[:, d] = np.bincount(inv, weights=points[:, d], minlength=len(counts))
    return out / counts[:, None]


def render_template_parts(
    *,
    fastener_cfg: FastenerConfig | None = None,
    scale: float = 1.0,
    voxel_mm: dict[str, float] | None = None,
    region_min: tuple[float, float, float] | None = None,
    region_max: tuple[float, float, float] | None = None,
    projector_baseline_mm: float | None = None,
    standoff_mm: float = 600.0,
) -> dict[str, Points]:
    """Camera-visible points of the bolt (+washer), base plate and insulation block.

    Args:
        fastener_cfg: Geometry (default ``FastenerConfig()``); the nominal fastener is used.
        scale: Render resolution (1 = 1280 x 1024 px, ~0.22 mm pixels on the plate).
        voxel_mm: Spacing per part (default ``DEFAULT_VOXEL_MM``).
        region_min, region_max: Optional template-frame box the points must lie in (e.g. the
            ROI, so the plate part stays around the fastener).
        projector_baseline_mm: The projector offset (default: the scanner's, 120 mm); 0 renders
            without shadows.
        standoff_mm: Camera height above the plate top at the nominal pose (mm).

    Returns:
        Part name -> (N, 3) points, template frame, mm.
    """
    vox = {**DEFAULT_VOXEL_MM, **(voxel_mm or {})}
    fa = make_fastener(None, fastener_cfg or FastenerConfig())
    cam = replace(
        ScannerConfig.ideal(scale),
        projector_baseline_mm=(
            ScannerConfig().projector_baseline_mm if projector_baseline_mm is None else projector_baseline_mm
        ),
        dropout_start_deg=MAX_INCIDENCE_DEG,
        dropout_full_deg=MAX_INCIDENCE_DEG + 1e-6,
    )
    rng = np.random.default_rng(0)
    T_nom = nominal_T_scan_template(standoff_mm)
    cam = replace(cam, standoff_mm=standoff_mm)
    s = scan_fastener(fa, 0, "tighten", rng, cam, true_angle_deg=0.0, T_scan_template=T_nom)
    p_t = transform_points(invert_transform(T_nom), s.scan.points)
    lab = s.truth.point_labels(s.scan)
    keep = np.ones(len(p_t), bool)
    if region_min is not None:
        keep &= np.all(p_t >= np.asarray(region_min, float), axis=1)
    if region_max is not None:
        keep &= np.all(p_t <= np.asarray(region_max, float), axis=1)
    out: dict[str, Points] = {}
    for part, labels in TEMPLATE_PARTS.items():
        sel = keep & np.isin(lab, [PART_ID[n] for n in labels])
        out[part] = voxel_centroids(p_t[sel], vox[part])
    return out
