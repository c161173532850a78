"""Drawers: one per stage result type (``functools.singledispatch``), nothing computed here.

``draw(result, ctx)`` puts a result into ``ctx.scene`` under ``ctx.root`` (the scan frame node,
posed in the world so the fastener's +z is up). Each layer is a frame node
``{root}/{layer.key}``; the layer toggles set that node's ``visible`` and its children follow.
Point clouds are sent as float32 (viser's float16 default quantises millimetre coordinates at
~600 mm to 0.25-0.5 mm). Clouds larger than ``ctx.budget`` are decimated by a deterministic
stride unless ``ctx.exact``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from functools import singledispatch
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import viser
import viser.transforms as vtf

from cpd_viewer.core.centerline import CenterlineResult
from cpd_viewer.core.checks import ChecksResult
from cpd_viewer.core.crop import CropResult
from cpd_viewer.core.features import FeaturesResult
from cpd_viewer.core.normals import NormalsResult
from cpd_viewer.core.plane import PlaneResult
from cpd_viewer.core.preprocess import PreprocessResult
from cpd_viewer.core.registration import RegistrationResult
from cpd_viewer.pipeline import STAGES, PipelineResult
from cpd_viewer.scan import Scan
from cpd_viewer.types import Points, Transform, invert_transform

PointShape = Literal["square", "diamond", "circle", "rounded", "sparkle"]
"""viser's point shapes (``SceneApi.add_point_cloud(point_shape=...)``)."""
Precision = Literal["float16", "float32"]
"""The dtype a point cloud is sent in."""


@dataclass(frozen=True)
class Layer:
    key: str
    label: str
    color: tuple[int, int, int]
    visible: bool
    """Shown by default."""
    stage: str
    """Pipeline stage that produces it ('scan' for the raw cloud)."""
    description: str


LAYERS: tuple[Layer, ...] = (
    Layer("raw", "Raw scan", (175, 175, 175), True, "scan", "every point of the file"),
    Layer(
        "preprocessed",
        "Preprocessed (ROI)",
        (80, 80, 80),
        False,
        "preprocess",
        "ROI cut, flying pixels removed; ROI box",
    ),
    Layer("template", "Registered template", (255, 127, 14), True, "registration", "bolt template at T_scan_template"),
    Layer(
        "boxes",
        "Crop regions",
        (214, 39, 40),
        True,
        "crop",
        "regions (template frame: boxes, cylinders, half-spaces) that remove bolt, plate, block, rail foot",
    ),
    Layer("rod", "Rod points", (44, 160, 44), True, "crop", "what the crops leave: the elastic rod"),
    Layer("normals", "Normals (oriented)", (23, 190, 207), False, "normals", "kNN PCA normals after orientation"),
    Layer("raw_normals", "Normals (raw PCA)", (227, 119, 194), False, "normals", "PCA normals before orientation"),
    Layer("centerline", "Centerline", (148, 40, 189), True, "centerline", "rod points shifted one radius inward"),
    Layer("plane", "Bolt-top plane", (31, 119, 180), True, "plane", "MSAC plane and its input points"),
    Layer(
        "projections", "Projection lines", (188, 160, 20), True, "features", "centerline points to the plane (sample)"
    ),
    Layer(
        "leaks",
        "Leaked part points",
        (255, 0, 0),
        True,
        "checks",
        "rod points that lie on template parts (the plausibility checks found them: the crops let them through)",
    ),
    Layer(
        "gap",
        "Arch gap (gap-plus)",
        (230, 85, 13),
        False,
        "descriptors",
        "the middle arch's underside above the insulation block, bar radius measured (the gap-plus feature)",
    ),
    Layer("picks", "Measurements", (0, 0, 0), True, "tools", "picked points and distances"),
)
LAYER_BY_KEY = {layer.key: layer for layer in LAYERS}


def world_from_scan(T_scan_template_nominal: Transform) -> Transform:
    """T_world_scan: the world is the nominal template frame (bolt axis at the origin, +z up)."""
    return invert_transform(np.asarray(T_scan_template_nominal, float))


@dataclass
class DrawContext:
    """Where and how to draw one session's results."""

    scene: viser.SceneApi
    root: str = "/scan"
    budget: int = 150_000
    """Most points sent per cloud (raw, preprocessed); 0 or ``exact`` sends all."""
    exact: bool = False
    normals_budget: int = 4000
    """Normals drawn as segments (a deterministic sample)."""
    projections_budget: int = 80
    """Projection lines drawn (a sample of the centerline)."""
    centerline_budget: int = 5000
    """Centerline points drawn (an even sample; ``exact`` sends all). The centerline is a curve:
    its ~20k points overdraw each pixel many times, which software WebGL pays for every frame
    (~80 ms of a ~200 ms frame), and 5k show the same band."""
    normal_length_mm: float = 3.0
    color_mode: str = "layer"
    """'layer' (solid layer colours), 'variation' (rod by surface variation), 'distance'
    (centerline by its distance to the bolt-top plane)."""
    point_size_mm: float = 0.5
    point_shape: PointShape = "circle"
    """viser point shape; 'circle' renders several times faster than 'rounded'/'square' in software WebGL."""
    pipeline: PipelineResult | None = None
    """The run being drawn (drawers of one stage read the inputs they need from it)."""
    shown: dict[str, tuple[Points, str]] = field(default_factory=dict)
    """layer -> (points sent, frame name) in the scan frame: what a click can pick."""
    counts: dict[str, tuple[int, int]] = field(default_factory=dict)
    """layer -> (points shown, points in the result), for the legend."""
    drawn: dict[str, int] = field(default_factory=dict)
    """stage -> id() of the result object last drawn (unchanged reused stages are skipped)."""
    color_drawn: str = "layer"
    visible: dict[str, bool] | None = None
    """Layer visibility (the Layers tab's): a hidden layer's points are not sent until it is
    shown (``skipped`` says which were left out)."""
    skipped: set[str] = field(default_factory=set)

    def layer(self, key: str) -> str:
        return f"{self.root}/{key}"


def decimate(n: int, budget: int, exact: bool) -> npt.NDArray[np.int64] | slice:
    """Indices of at most ``budget`` of ``n`` points, evenly strided (all when ``exact``)."""
    if exact or budget <= 0 or n <= budget:
        return slice(None)
    return np.linspace(0, n - 1, budget).astype(np.int64)


_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)


def colormap(values: npt.ArrayLike, lo: float | None = None, hi: float | None = None) -> npt.NDArray[np.uint8]:
    """(N, 3) uint8 viridis-like colours of ``values`` scaled to [lo, hi] (default: 2nd-98th percentile)."""
    v = np.asarray(values, float)
    if len(v) == 0:
        return np.zeros((0, 3), np.uint8)
    lo = float(np.percentile(v, 2)) if lo is None else lo
    hi = float(np.percentile(v, 98)) if hi is None else hi
    t = np.clip((v - lo) / max(hi - lo, 1e-12), 0, 1) * (len(_VIRIDIS) - 1)
    i = np.minimum(t.astype(int), len(_VIRIDIS) - 2)
    f = (t - i)[:, None]
    return (_VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f).astype(np.uint8)


F16_MAX_MM = 512.0
"""Clouds whose points lie within this distance of their centre go out as float16 (the step is at
most 0.5 mm at the edge, 0.03 mm within 64 mm of the centre): half the bytes of float32. The
exact points stay on the server (``DrawContext.shown``): picking and measuring use them."""


def compact_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, Precision]:
    """(points to send, their offset, precision): centred on the box middle (rounded to 1 mm)
    and float16 when they fit ``F16_MAX_MM``, else float32 as they are."""
    pts = np.asarray(points)
    if len(pts) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(3), "float32"
    centre = np.round((pts.min(axis=0) + pts.max(axis=0)) / 2.0)
    rel = pts - centre
    if np.abs(rel).max() <= F16_MAX_MM:
        return np.ascontiguousarray(rel, dtype=np.float16), centre, "float16"
    return np.ascontiguousarray(pts, dtype=np.float32), np.zeros(3), "float32"


def _hidden(ctx: DrawContext, key: str) -> bool:
    """Leave a hidden layer's data unsent (remember it, so showing the layer redraws it)."""
    if ctx.visible is not None and not ctx.visible.get(key, True):
        ctx.skipped.add(key)
        return True
    ctx.skipped.discard(key)
    return False


def _cloud(
    ctx: DrawContext,
    key: str,
    points: Points,
    *,
    name: str = "points",
    colors: Any = None,
    size: float | None = None,
    budget: bool | int = False,
) -> None:
    """Send one layer's cloud: ``budget`` True decimates to the display budget, a number to at
    most that many points (and the display budget)."""
    layer = LAYER_BY_KEY[key]
    if _hidden(ctx, key):
        with contextlib.suppress(Exception):  # not there
            ctx.scene.remove_by_name(f"{ctx.layer(key)}/{name}")
        ctx.shown.pop(key, None)
        ctx.counts[key] = (0, len(points))
        return
    limit = ctx.budget if budget is True else min(int(budget), ctx.budget) if budget else 0
    sel = decimate(len(points), limit, ctx.exact) if budget else slice(None)
    exact = np.asarray(points[sel], dtype=np.float64)
    pts, offset, precision = compact_points(exact)
    col = (
        layer.color
        if colors is None
        else (colors[sel] if isinstance(colors, np.ndarray) and colors.ndim == 2 else colors)
    )
    node = f"{ctx.layer(key)}/{name}"
    ctx.scene.add_point_cloud(
        node,
        pts,
        col,
        point_size=size or ctx.point_size_mm,
        precision=precision,
        point_shape=ctx.point_shape,
        position=tuple(offset),
    )
    ctx.shown[key] = (exact, node)
    ctx.counts[key] = (len(pts), len(points))


def _remove(ctx: DrawContext, *keys: str) -> None:
    for key in keys:
        for child in ("points", "lines", "frame", "label", "disk", "top", "roi", "pose"):
            with contextlib.suppress(Exception):  # not there
                ctx.scene.remove_by_name(f"{ctx.layer(key)}/{child}")
        ctx.shown.pop(key, None)
        ctx.counts.pop(key, None)


def _pose(T: Transform) -> tuple[np.ndarray, np.ndarray]:
    se3 = vtf.SE3.from_matrix(np.asarray(T, float))
    return se3.rotation().wxyz, se3.translation()


_BOX_EDGES = np.array([(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)])


def box_edges(boxes: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(12 B, 2, 3) float32 edge segments of axis-aligned boxes given as (min, max) corners."""
    segs = []
    for lo, hi in boxes:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        segs.append(c[_BOX_EDGES])
    return np.concatenate(segs).astype(np.float32) if segs else np.zeros((0, 2, 3), np.float32)


def region_edges(regions: Any) -> np.ndarray:
    """(S, 2, 3) float32 wireframe segments of crop regions (boxes, cylinders, half-spaces, ...),
    template frame: each region's own ``edges()``."""
    segs = [np.asarray(r.edges(), np.float64) for r in regions]
    return np.concatenate(segs).astype(np.float32) if segs else np.zeros((0, 2, 3), np.float32)


def _box(ctx: DrawContext, name: str, lo: np.ndarray, hi: np.ndarray, color: tuple[int, int, int]) -> None:
    """Wireframe AABBs as line segments: one draw call, far cheaper than wireframe meshes."""
    ctx.scene.add_line_segments(name, box_edges([(lo, hi)]), color, thickness=1.5, thickness_units="screen")


@singledispatch
def draw(result: Any, ctx: DrawContext) -> None:
    """Draw a stage result (or a whole ``PipelineResult``) into ``ctx.scene``."""
    raise TypeError(f"no drawer for {type(result).__name__}")


@draw.register
def _(scan: Scan, ctx: DrawContext) -> None:
    colors = None if ctx.color_mode == "layer" or scan.colors is None else scan.colors
    _cloud(ctx, "raw", scan.points, colors=colors, budget=True, size=ctx.point_size_mm)


@draw.register
def _(res: PreprocessResult, ctx: DrawContext) -> None:
    _cloud(ctx, "preprocessed", res.points, budget=True, size=ctx.point_size_mm * 1.2)
    wxyz, pos = _pose(res.T_scan_roi)
    ctx.scene.add_frame(f"{ctx.layer('preprocessed')}/pose", show_axes=False, wxyz=wxyz, position=pos)
    _box(ctx, f"{ctx.layer('preprocessed')}/pose/roi", res.roi_min, res.roi_max, (120, 120, 120))


@draw.register
def _(res: RegistrationResult, ctx: DrawContext) -> None:
    key = "template"
    _cloud(ctx, key, res.aligned, size=ctx.point_size_mm * 1.6)
    wxyz, pos = _pose(res.T_scan_template)
    ctx.scene.add_frame(f"{ctx.layer(key)}/frame", axes_length=20.0, axes_radius=0.8, wxyz=wxyz, position=pos)
    top = res.T_scan_template[:3, :3] @ np.array([0, 0, 60.0]) + res.T_scan_template[:3, 3]
    rmse = f"{res.rmse:.3f} mm" if np.isfinite(res.rmse) else "n/a"
    ctx.scene.add_label(
        f"{ctx.layer(key)}/label",
        f"{res.method} registration: fitness {res.fitness:.3f}, RMSE {rmse}",
        position=top,
        font_screen_scale=0.8,
    )


@draw.register
def _(res: CropResult, ctx: DrawContext) -> None:
    # Boxes: a parent frame carries T_scan_template; the template-frame AABBs are its children.
    wxyz, pos = _pose(res.T_scan_template)
    base = f"{ctx.layer('boxes')}/pose"
    ctx.scene.add_frame(base, show_axes=False, wxyz=wxyz, position=pos)
    color = LAYER_BY_KEY["boxes"].color
    ctx.scene.add_line_segments(
        f"{base}/removal", region_edges(res.boxes), color, thickness=0.8, thickness_units="screen"
    )
    _box(ctx, f"{base}/roi", res.roi.min, res.roi.max, (150, 150, 150))
    ctx.counts["boxes"] = (len(res.boxes), len(res.boxes))
    _draw_rod(res, ctx)
    pts, offset, precision = compact_points(res.bolt_top_points)
    ctx.scene.add_point_cloud(
        f"{ctx.layer('plane')}/top",
        pts,
        (90, 150, 220),
        point_size=ctx.point_size_mm * 1.2,
        precision=precision,
        point_shape=ctx.point_shape,
        position=tuple(offset),
    )


def _draw_rod(res: CropResult, ctx: DrawContext) -> None:
    colors = None
    p = ctx.pipeline
    if (
        ctx.color_mode == "variation"
        and p is not None
        and p.normals is not None
        and len(p.normals.surface_variation) == len(res.rod_points)
    ):
        colors = colormap(p.normals.surface_variation, 0.0, 0.05)
    _cloud(ctx, "rod", res.rod_points, colors=colors, size=ctx.point_size_mm * 1.4)


def _segments(start: Points, end: Points) -> np.ndarray:
    return np.ascontiguousarray(np.stack([start, end], axis=1), dtype=np.float32)


@draw.register
def _(res: NormalsResult, ctx: DrawContext) -> None:
    p = ctx.pipeline
    if p is None or p.crop is None or len(p.crop.rod_points) != len(res.normals):
        _remove(ctx, "normals", "raw_normals")
        return
    pts = p.crop.rod_points
    sel = decimate(len(pts), ctx.normals_budget, False)
    a = pts[sel]
    L = ctx.normal_length_mm
    for key, nrm in (("normals", res.normals), ("raw_normals", res.raw_normals)):
        if _hidden(ctx, key):
            ctx.counts[key] = (0, len(pts))
            continue
        ctx.scene.add_line_segments(
            f"{ctx.layer(key)}/lines",
            _segments(a, a + L * nrm[sel]),
            LAYER_BY_KEY[key].color,
            thickness=1.5,
            thickness_units="screen",
        )
        ctx.counts[key] = (len(a), len(pts))
    if ctx.color_mode == "variation":
        _draw_rod(p.crop, ctx)


@draw.register
def _(res: CenterlineResult, ctx: DrawContext) -> None:
    colors = None
    p = ctx.pipeline
    if (
        ctx.color_mode == "distance"
        and p is not None
        and p.features is not None
        and len(p.features.distances) == len(res.points)
    ):
        colors = colormap(p.features.distances)
    _cloud(ctx, "centerline", res.points, colors=colors, size=ctx.point_size_mm * 1.8, budget=ctx.centerline_budget)


@draw.register
def _(res: PlaneResult, ctx: DrawContext) -> None:
    n = np.asarray(res.normal, float)
    # A thin disk-like box in the plane: its z axis along the normal.
    x = np.cross(n, [0.0, 1.0, 0.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(n, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    R = np.stack([x, y, n], axis=1)
    c = res.centroid - res.signed_distance(res.centroid[None])[0] * n
    ctx.scene.add_box(
        f"{ctx.layer('plane')}/disk",
        color=LAYER_BY_KEY["plane"].color,
        dimensions=(60.0, 60.0, 0.08),
        wxyz=vtf.SO3.from_matrix(R).wxyz,
        position=c,
        opacity=0.35,
        side="double",
    )
    ctx.counts["plane"] = (int(len(res.inliers)), int(res.n_points))


@draw.register
def _(res: FeaturesResult, ctx: DrawContext) -> None:
    p = ctx.pipeline
    if p is None or p.centerline is None or p.plane is None or len(p.centerline.points) == 0:
        _remove(ctx, "projections")
        return
    pts = p.centerline.points
    sel = decimate(len(pts), ctx.projections_budget, False)
    a = pts[sel]
    b = p.plane.project(a)
    ctx.scene.add_line_segments(
        f"{ctx.layer('projections')}/lines",
        _segments(a, b),
        LAYER_BY_KEY["projections"].color,
        thickness=1.0,
        thickness_units="screen",
    )
    ctx.counts["projections"] = (len(a), len(pts))
    if ctx.color_mode == "distance":
        draw(p.centerline, ctx)


@draw.register
def _(res: ChecksResult, ctx: DrawContext) -> None:
    p = ctx.pipeline
    if p is None or p.crop is None or len(res.leak_index) == 0:
        _remove(ctx, "leaks")
        ctx.counts["leaks"] = (0, 0)
        return
    pts = p.crop.rod_points[res.leak_index]
    _cloud(ctx, "leaks", pts, size=ctx.point_size_mm * 2.5)
    ctx.counts["leaks"] = (len(pts), len(pts))


def draw_arch_gap(desc: Any, res: PipelineResult, block_top_box: dict | None, ctx: DrawContext) -> None:
    """The gap-plus measurement: the block-top level over its box, a segment from the block top up
    to the arch underside where the gap is smallest, the bar radius above it, and a label.

    Args:
        desc: ``cpd_viewer.descriptors.Descriptors`` of ``res``.
        block_top_box: the template's ``midpoint_gap.block_top_box`` ({"min", "max"}, template frame).
    """
    from cpd_viewer.types import transform_points

    g = desc.gap
    key = "gap"
    if res.registration is None or not np.isfinite(g.gap_mm):
        _remove(ctx, key)
        return
    T = res.registration.T_scan_template
    x, y = g.arch_xy_mm
    z0, z1, z2 = g.block_top_z_mm, g.block_top_z_mm + g.gap_mm, g.arch_axis_z_mm
    seg_list = [[(x, y, z0), (x, y, z1)], [(x, y, z1), (x, y, z2)]]
    if block_top_box is not None:
        lo, hi = np.asarray(block_top_box["min"], float), np.asarray(block_top_box["max"], float)
        c = [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
        seg_list += [[(*c[i], z0), (*c[(i + 1) % 4], z0)] for i in range(4)]
    segs_t = np.asarray(seg_list, float)
    segs = transform_points(T, segs_t.reshape(-1, 3)).reshape(-1, 2, 3).astype(np.float32)
    color = LAYER_BY_KEY[key].color
    colors = np.tile(np.asarray(color, np.uint8), (len(segs), 2, 1))
    colors[1] = (120, 120, 120)  # the bar radius: grey
    ctx.scene.add_line_segments(f"{ctx.layer(key)}/lines", segs, colors, thickness=3.0, thickness_units="screen")
    top = transform_points(T, np.array([[x, y, z2 + 12.0]]))[0]
    ctx.scene.add_label(
        f"{ctx.layer(key)}/label",
        f"arch gap {g.gap_mm:.3f} mm (bar r {g.radius_mm:.3f} mm)",
        position=top,
        font_screen_scale=0.8,
    )


_STAGE_LAYERS = {
    "preprocess": ("preprocessed",),
    "registration": ("template",),
    "crop": ("boxes", "rod"),
    "normals": ("normals", "raw_normals"),
    "centerline": ("centerline",),
    "plane": ("plane",),
    "features": ("projections",),
    "checks": ("leaks",),
}


@draw.register
def _(res: PipelineResult, ctx: DrawContext) -> None:
    """Every stage that ran; stages unchanged since the last draw (same object) are skipped."""
    ctx.pipeline = res
    recolor = ctx.color_mode != ctx.color_drawn
    for stage in STAGES:
        r = getattr(res, stage)
        if r is None:
            _remove(ctx, *_STAGE_LAYERS[stage])
            if stage == "crop":
                _remove(ctx, "plane")
            ctx.drawn.pop(stage, None)
            continue
        if ctx.drawn.get(stage) == id(r) and not recolor:
            continue
        draw(r, ctx)
        ctx.drawn[stage] = id(r)
    ctx.color_drawn = ctx.color_mode


def clear_layer(ctx: DrawContext, key: str) -> None:
    """Remove one layer's content."""
    _remove(ctx, key)


def clear(ctx: DrawContext) -> None:
    """Remove every stage layer's content (a new scan is coming)."""
    _remove(ctx, *(layer.key for layer in LAYERS if layer.key != "picks"))
    with contextlib.suppress(Exception):  # not drawn yet
        ctx.scene.remove_by_name(f"{ctx.layer('plane')}/top")
    ctx.drawn.clear()
    ctx.pipeline = None
