"""Meshes of the WJ-8 fastener's parts and the W1 clip's centerline, template frame, mm.

Frame and nominal dimensions: ``docs/design.md``. Everything here is deterministic geometry; the
per-fastener variation and the deformation with the bolt angle live in ``deform.py``.

The clip is a tube swept along a dense centerline: a C2 cubic spline through control points,
resampled at (nearly) uniform arc length, with rotation-minimizing ring frames (double reflection,
Wang et al. 2008), so consecutive rings are not twisted and the facets stay rectangular.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import trimesh
from scipy.interpolate import make_interp_spline

from cpd_viewer.types import Points, Transform, transform_points

# --- part labels ---------------------------------------------------------------------------------

PARTS: tuple[str, ...] = (
    "none",
    "slab",
    "plate_pad",
    "base_plate",
    "rail_pad",
    "rail",
    "insulation_block",
    "washer",
    "bolt",
    "rod",
    "rod_end",
)
"""Per-pixel part labels of the renderer; the index is the label value (0 = no point)."""

PART_ID: dict[str, int] = {name: i for i, name in enumerate(PARTS)}
"""Part name -> label value."""

# --- nominal dimensions (template frame, mm; docs/design.md) -------------------------------------

PLATE_MIN = (-90.0, -95.0, -16.0)
PLATE_MAX = (90.0, 200.0, 0.0)
SLAB_TOP_Z = -26.0
RAIL_PAD_TOP_Z = 4.0
RAIL_FOOT_EDGE_Y = 40.0
RAIL_FOOT_EDGE_TOP_Z = 15.0
RAIL_FOOT_SLOPE = 0.25
"""The foot's top rises 1:4 from its edge towards the web."""
RAIL_FOOT_FAR_Y = 190.0
RAIL_WEB_Y = 115.0
RAIL_WEB_HALF_MM = 8.25
RAIL_HEAD_HALF_MM = 36.5
RAIL_HEAD_TOP_Z = 176.0
RAIL_HEAD_BOTTOM_Z = 140.0
RAIL_WEB_TOP_Z = 128.0
RAIL_HALF_LENGTH_MM = 500.0
BLOCK_MIN = (-45.0, 18.0, 0.0)
BLOCK_MAX = (45.0, 40.0, 20.0)
WASHER_R_IN = 12.5
WASHER_R_OUT = 26.0
WASHER_THICKNESS = 4.0
BOLT_HEAD_R = 18.0
BOLT_HEAD_HEIGHT = 14.0

# The free clip (theta = 0, nominal): heights of its centerline.
CLIP_TOE_Z = 26.0
"""Toe centerline height near the contact (placed exactly on the foot later)."""
CLIP_LEG_Z = 31.0
"""Inner legs' centerline height under the washer: washer bottom at 37.5, bolt top at 55.5; their
underside clears the insulation block by ~4.4 mm (2.2 mm at the full angle)."""
CLIP_REAR_Z = 35.5
"""Rear arcs' centerline height (the spring arms rise from the toes to them)."""


def foot_top_z(y_local: npt.ArrayLike) -> np.ndarray:
    """Nominal rail foot top height at rail-local ``y`` (mm); valid between the edge and the web."""
    return RAIL_FOOT_EDGE_TOP_Z + RAIL_FOOT_SLOPE * (np.asarray(y_local, float) - RAIL_FOOT_EDGE_Y)


# --- mesh primitives -----------------------------------------------------------------------------


def _mesh(v: np.ndarray, f: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(vertices=np.asarray(v, float), faces=np.asarray(f, np.int64), process=False)


def box_mesh(lo: npt.ArrayLike, hi: npt.ArrayLike) -> trimesh.Trimesh:
    """Closed axis-aligned box from corner ``lo`` to ``hi`` (mm), outward normals."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(extents=hi - lo)
    m.apply_translation((lo + hi) / 2)
    return _mesh(m.vertices, m.faces)


def prism_x_mesh(polygon_yz: npt.ArrayLike, x0: float, x1: float) -> trimesh.Trimesh:
    """A convex polygon in the y-z plane extruded along x from ``x0`` to ``x1`` (closed).

    Args:
        polygon_yz: (K, 3 <= K) convex polygon vertices (y, z), counter-clockwise seen from +x.
    """
    p = np.asarray(polygon_yz, float)
    k = len(p)
    v0 = np.column_stack([np.full(k, x0), p])
    v1 = np.column_stack([np.full(k, x1), p])
    v = np.vstack([v0, v1])
    faces = []
    for i in range(k):
        j = (i + 1) % k
        faces += [[i, j, k + j], [i, k + j, k + i]]  # side quad, outward for a CCW polygon
    for i in range(1, k - 1):
        faces += [[0, i + 1, i], [k, k + i, k + i + 1]]  # caps: -x and +x
    return _mesh(v, np.array(faces))


def annulus_mesh(r_in: float, r_out: float, z0: float, z1: float, n: int = 180) -> trimesh.Trimesh:
    """Closed flat ring (washer) about the z axis between heights ``z0`` < ``z1`` (mm)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(a), np.sin(a)
    rings = [(r_out, z0), (r_out, z1), (r_in, z1), (r_in, z0)]
    v = np.vstack([np.column_stack([r * c, r * s, np.full(n, z)]) for r, z in rings])
    faces = []
    for q in range(4):  # outer wall, top, inner wall, bottom
        a0, a1 = q * n, ((q + 1) % 4) * n
        for i in range(n):
            j = (i + 1) % n
            faces += [[a0 + i, a0 + j, a1 + j], [a0 + i, a1 + j, a1 + i]]
    return _mesh(v, np.array(faces))


def cylinder_mesh(r: float, z0: float, z1: float, n: int = 180) -> trimesh.Trimesh:
    """Closed cylinder about the z axis, flat top and bottom (mm)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(a), np.sin(a)
    v = np.vstack(
        [
            np.column_stack([r * c, r * s, np.full(n, z0)]),
            np.column_stack([r * c, r * s, np.full(n, z1)]),
            [[0, 0, z0], [0, 0, z1]],
        ]
    )
    faces = []
    for i in range(n):
        j = (i + 1) % n
        faces += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return _mesh(v, np.array(faces))


def hex_head_mesh(
    half_flats_mm: float, z0: float, z1: float, chamfer_deg: float = 30.0, top_diameter_ratio: float = 0.95
) -> trimesh.Trimesh:
    """A hexagon head about the z axis from ``z0`` to ``z1`` with a conical top chamfer (mm).

    The flat top is the disk of radius ``top_diameter_ratio * half_flats_mm`` (ISO 4014 style:
    the bearing-face/top diameter is about 0.95 of the width across flats); outside it a cone
    falls at ``chamfer_deg`` from the top face and cuts the corners (and, a little, the flats).
    Two flats are perpendicular to x. The solid is convex (a hexagonal prism cut by a cone), so
    it is the convex hull of a dense sample of its edges.

    Args:
        half_flats_mm: Half the width across flats (the flats' distance from the axis).
        z0, z1: Bottom and top heights.
        chamfer_deg: Chamfer angle from the top face (0: a plain hexagonal prism).
        top_diameter_ratio: Radius of the flat top / ``half_flats_mm`` (with a chamfer).
    """
    a = half_flats_mm
    corners = np.array(
        [
            [
                a / math.cos(math.pi / 6) * math.cos(k * math.pi / 3 + math.pi / 6),
                a / math.cos(math.pi / 6) * math.sin(k * math.pi / 3 + math.pi / 6),
            ]
            for k in range(6)
        ]
    )
    pts = [np.column_stack([corners, np.full(6, z0)])]
    if chamfer_deg <= 0:
        pts.append(np.column_stack([corners, np.full(6, z1)]))
    else:
        r_top = top_diameter_ratio * a
        tan_c = math.tan(math.radians(chamfer_deg))
        phi = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
        # the top disk's rim
        pts.append(np.column_stack([r_top * np.cos(phi), r_top * np.sin(phi), np.full(len(phi), z1)]))
        # where the cone meets the six side faces: radius of the hexagon boundary at each angle
        sector = (phi + math.pi / 6) % (math.pi / 3) - math.pi / 6  # angle from the nearest flat's normal
        r_hex = a / np.cos(sector)
        z_cut = z1 - np.maximum(r_hex - r_top, 0.0) * tan_c
        if np.any(z_cut <= z0):
            raise ValueError("hex_head_mesh: the chamfer cuts through the whole head; lower chamfer_deg")
        pts.append(np.column_stack([r_hex * np.cos(phi), r_hex * np.sin(phi), z_cut]))
        # the vertical edges up to where the chamfer starts
        pts.append(np.column_stack([corners, np.full(6, z1 - (a / math.cos(math.pi / 6) - r_top) * tan_c)]))
    hull = trimesh.convex.convex_hull(np.vstack(pts))
    return _mesh(hull.vertices, hull.faces)


def plane_patch_mesh(z: float, half_extent_mm: float) -> trimesh.Trimesh:
    """A horizontal square at height ``z`` facing +z (the slab surface seen by the camera)."""
    e = half_extent_mm
    v = np.array([[-e, -e, z], [e, -e, z], [e, e, z], [-e, e, z]])
    return _mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))


def rail_pieces_yz() -> list[np.ndarray]:
    """The rail profile (rail-local y, z) as three convex CCW polygons: foot, web, head.

    Foot: edge at y = 40 from z = 4 (on the 4 mm rail pad) to 15, top rising 1:4 to the web; web
    16.5 thick at y = 115; head 73 wide with its top at z = 176. Fillets are left out.
    """
    yw0, yw1 = RAIL_WEB_Y - RAIL_WEB_HALF_MM, RAIL_WEB_Y + RAIL_WEB_HALF_MM
    z_near = float(foot_top_z(yw0))
    z_far = RAIL_FOOT_EDGE_TOP_Z + RAIL_FOOT_SLOPE * (RAIL_FOOT_FAR_Y - yw1)
    yh0, yh1 = RAIL_WEB_Y - RAIL_HEAD_HALF_MM, RAIL_WEB_Y + RAIL_HEAD_HALF_MM
    foot = np.array(
        [
            [RAIL_FOOT_EDGE_Y, RAIL_PAD_TOP_Z],
            [RAIL_FOOT_FAR_Y, RAIL_PAD_TOP_Z],
            [RAIL_FOOT_FAR_Y, RAIL_FOOT_EDGE_TOP_Z],
            [yw1, z_far],
            [yw0, z_near],
            [RAIL_FOOT_EDGE_Y, RAIL_FOOT_EDGE_TOP_Z],
        ]
    )
    web = np.array([[yw0, z_near], [yw1, z_far], [yw1, RAIL_WEB_TOP_Z], [yw0, RAIL_WEB_TOP_Z]])
    head = np.array(
        [
            [yw0, RAIL_WEB_TOP_Z],
            [yw1, RAIL_WEB_TOP_Z],
            [yh1, RAIL_HEAD_BOTTOM_Z],
            [yh1, RAIL_HEAD_TOP_Z],
            [yh0, RAIL_HEAD_TOP_Z],
            [yh0, RAIL_HEAD_BOTTOM_Z],
        ]
    )
    return [foot, web, head]


def transformed(mesh: trimesh.Trimesh, T: Transform) -> trimesh.Trimesh:
    """A copy of ``mesh`` with vertices mapped by ``T`` (4 x 4)."""
    return _mesh(transform_points(T, mesh.vertices), mesh.faces)


# --- clip centerline -----------------------------------------------------------------------------


@dataclass(frozen=True)
class ClipLayout:
    """Plan-view layout of an omega (W-shaped) spring clip, free state, clip frame = nominal
    template frame (mm). The clip is symmetric about x = 0; only its right half is given."""

    name: str
    apex_y: float
    """The middle arch's apex (0, apex_y); the arch is a half circle of ``arch_radius``."""
    arch_radius: float
    leg_x: float
    """The inner legs run straight along y at x = +-leg_x under the washer ..."""
    leg_y: tuple[float, float]
    """... from y = leg_y[0] (front) to leg_y[1] (rear; level there)."""
    rear_centre: tuple[float, float]
    """Centre of the rear arc (a half circle from the leg to the arm) and its radius."""
    rear_radius: float
    arm_y: tuple[float, float, float]
    """y of the spring arm's samples between the rear arc and the toe (3 values)."""
    arm_dx: tuple[float, float, float]
    """x offsets of those samples from the rear arc's outer x (the arm converges on the toe)."""
    low: tuple[float, float]
    """(x, y) of the arm's lowest point over the rail foot."""
    toe: tuple[float, float]
    """(x, y) of the toe's contact with the rail foot."""
    tip: tuple[float, float]
    """(x, y) of the toe's tip (curling up off the foot)."""
    toe_z: float = 26.0
    leg_z: float = 31.0
    rear_z: float = 35.5


CLIP_LAYOUTS: dict[str, ClipLayout] = {
    "w1": ClipLayout(
        name="w1",
        apex_y=36.0,
        arch_radius=14.0,
        leg_x=14.0,
        leg_y=(22.0, -22.0),
        rear_centre=(41.0, -50.0),
        rear_radius=27.0,
        arm_y=(-30.0, -5.0, 20.0),
        arm_dx=(0.0, -0.4, -1.4),
        low=(64.6, 45.0),
        toe=(62.8, 56.5),
        tip=(62.0, 61.5),
    ),
    "w2": ClipLayout(
        name="w2",
        apex_y=37.0,
        arch_radius=16.5,
        leg_x=16.5,
        leg_y=(20.5, -24.0),
        rear_centre=(40.0, -54.0),
        rear_radius=23.5,
        arm_y=(-34.0, -8.0, 18.0),
        arm_dx=(-0.5, -1.5, -3.0),
        low=(58.5, 44.0),
        toe=(57.0, 55.0),
        tip=(56.5, 60.5),
        toe_z=26.0,
        leg_z=32.0,
        rear_z=38.5,
    ),
}
"""Clip layouts: 'w1' the WJ-8's W1 clip (docs/design.md); 'w2' another omega clip (legs wider
apart, a rounder and larger middle arch, a tighter rear arc, shorter spring arms with the toes
nearer the bolt: a different lever ratio along the arms)."""


def clip_control_points(
    arch_z: float, layout: ClipLayout | str = "w1"
) -> tuple[Points, np.ndarray, np.ndarray, dict[str, int]]:
    """Control points of the free clip's centerline (clip frame = nominal template frame).

    Order: toe L -> spring arm L -> rear arc L -> inner leg L -> middle arch -> inner leg R ->
    rear arc R -> spring arm R -> toe R. Toes near (+-62, 58), arms along x ~ +-68, rear arcs
    centred at (+-41, -50) (radius 27), inner legs at x = +-14 (straight and level under the
    washer, y in [-22, 22]), the middle arch a half circle of radius 14 about (0, 22) with its apex
    at (0, 36).

    The plan view (x, y) of every point is interpolated by a C2 spline; the height is a C2
    profile through the points flagged as height knots, with the given slopes (see
    :func:`clip_centerline`). The toes lie along the rail foot's 1:4 slope where they touch it and
    curl up towards their tips.

    Args:
        arch_z: Centerline height at the arch apex (mm).

    Returns:
        (K, 3) control points, (K,) bool height-knot flags, (K,) knot slopes dz/ds (along the
        curve's order, over the plan-view arc length), and named indices ('toe_L', 'leg_L' (rear
        arc L ends, inner leg L begins), 'apex', 'leg_R', 'toe_R').
    """
    lay = CLIP_LAYOUTS[layout] if isinstance(layout, str) else layout
    zt, zl, zr = lay.toe_z, lay.leg_z, lay.rear_z
    za = arch_z
    ra, ya = lay.arch_radius, lay.apex_y
    yc = ya - ra  # the arch's centre
    c30, s60 = math.cos(math.radians(30)), math.sin(math.radians(60))
    lx, (ly0, ly1) = lay.leg_x, lay.leg_y
    (cx, cy), rr = lay.rear_centre, lay.rear_radius
    # (x, y, z, is_height_knot, slope dz/ds towards the right toe), from the apex to the right toe
    right = [
        (0.0, ya, za, True, 0.0),  # arch apex
        (0.5 * ra, yc + ra * s60, za, False, 0.0),
        (ra * c30, yc + 0.5 * ra, za, False, 0.0),
        (lx, ly0, zl, True, 0.0),  # inner leg, level under the washer from its front rim ...
        (lx, 0.5 * (ly0 + ly1), zl, False, 0.0),
        (lx, ly1, zl, True, 0.0),  # ... to its rear rim
        (lx + 0.1, 0.5 * (ly1 + cy) - 1.0, zl, False, 0.0),
        (cx - rr, cy, zl, False, 0.0),  # the rear arc begins
    ]
    for deg in (45.0, 90.0, 135.0):  # rear arc, from the leg to the arm
        a = math.radians(180.0 - deg)
        right.append((cx + rr * math.cos(a), cy - rr * math.sin(a), zr, deg == 90.0, 0.0))
    toe_slope = RAIL_FOOT_SLOPE * 0.99  # along the toe (mostly +y): parallel to the foot's 1:4 top
    arm_x = cx + rr
    low_dy = lay.toe[1] - lay.low[1]
    right += [
        (arm_x, cy, zr, True, 0.0),  # the arm begins: the highest part of the clip
        *[(arm_x + dx, y, zr, False, 0.0) for dx, y in zip(lay.arm_dx, lay.arm_y, strict=True)],  # falling to the toe
        # the arm's lowest point, over the foot; from here the toe climbs the 1:4 slope, its own
        # slope growing from 0 to the foot's (so it first touches the foot at the next knot)
        (lay.low[0], lay.low[1], zt - 0.5 * low_dy * toe_slope, True, 0.0),
        (lay.toe[0], lay.toe[1], zt, True, toe_slope),  # toe: lies along the foot where it touches it
        (
            lay.tip[0],
            lay.tip[1],
            zt + (lay.tip[1] - lay.toe[1]) * 1.01 * toe_slope + 0.6,
            True,
            toe_slope + 0.25,
        ),  # tip, curling up off it
    ]
    i_leg = 7  # where the rear arc ends and the inner leg begins
    r = np.array(right)
    left = r[::-1] * np.array([-1.0, 1.0, 1.0, 1.0, -1.0])  # mirrored, and walked the other way
    full = np.vstack([left, r[1:]])
    n = len(full)
    apex = len(r) - 1
    names = {"toe_L": 0, "leg_L": apex - i_leg, "apex": apex, "leg_R": apex + i_leg, "toe_R": n - 1}
    return full[:, :3], full[:, 3].astype(bool), full[:, 4], names


@dataclass(frozen=True)
class Centerline:
    """A dense, (nearly) uniform arc-length polyline; template frame, mm."""

    points: Points
    """(M, 3) samples."""

    s: npt.NDArray[np.float64]
    """(M,) arc length of each sample from the first (mm)."""

    tangents: npt.NDArray[np.float64]
    """(M, 3) unit tangents."""

    knot_s: npt.NDArray[np.float64] | None = None
    """(K,) arc length at each control point, when built from control points."""

    @property
    def length(self) -> float:
        return float(self.s[-1])


def smootherstep(u: npt.ArrayLike) -> np.ndarray:
    """C2 ramp 6u^5 - 15u^4 + 10u^3 on [0, 1] (0 below, 1 above); zero slope and curvature at both ends."""
    v = np.clip(np.asarray(u, float), 0.0, 1.0)
    return v * v * v * (v * (6.0 * v - 15.0) + 10.0)


def height_profile(
    s: np.ndarray, knot_s: np.ndarray, knot_z: np.ndarray, knot_dz: np.ndarray | None = None
) -> np.ndarray:
    """C2 height through knots: quintic Hermite pieces with the knots' heights and slopes and zero
    curvature at every knot (slope 0 everywhere gives smootherstep steps; equal knots stay level).

    Args:
        s: (n,) where to evaluate. knot_s: (K,) increasing knot positions. knot_z: (K,) heights.
        knot_dz: (K,) slopes dz/ds at the knots (default 0).
    """
    knot_dz = np.zeros_like(knot_z) if knot_dz is None else np.asarray(knot_dz, float)
    i = np.clip(np.searchsorted(knot_s, s, side="right") - 1, 0, len(knot_s) - 2)
    L = knot_s[i + 1] - knot_s[i]
    u = np.clip((s - knot_s[i]) / L, 0.0, 1.0)
    u3 = u * u * u
    h01 = u3 * (10.0 + u * (-15.0 + 6.0 * u))
    h10 = u + u3 * (-6.0 + u * (8.0 - 3.0 * u))
    h11 = u3 * (-4.0 + u * (7.0 - 3.0 * u))
    return knot_z[i] + (knot_z[i + 1] - knot_z[i]) * h01 + L * (knot_dz[i] * h10 + knot_dz[i + 1] * h11)


def clip_centerline(
    ctrl: Points,
    z_knots: np.ndarray,
    step_mm: float,
    offset: Callable[[np.ndarray, float], np.ndarray] | None = None,
    z_slopes: np.ndarray | None = None,
) -> Centerline:
    """The dense centerline: plan view by a C2 spline, height by a C2 profile, uniform arc length.

    The plan view (x, y) is a natural cubic interpolating spline through all control points
    (chord-length parameter); the height is :func:`height_profile` through the flagged knots,
    over the plan-view arc length. An optional smooth ``offset(s, L) -> (n, 3)`` (s the plan-view
    arc length, L its total) is added, then the curve is resampled every ~``step_mm`` of 3D arc
    length (from a 20x finer sampling; equal spacing to < 0.1 %).

    Args:
        ctrl: (K, 3) control points; ``z`` is used at the height knots only.
        z_knots: (K,) bool: which control points fix the height (the first and last must).
        step_mm: Target sample spacing along the curve (mm).
        offset: Optional smooth perturbation (mm).
        z_slopes: (K,) slopes dz/ds at the height knots (default 0: level knots).
    """
    ctrl = np.asarray(ctrl, float)
    z_knots = np.asarray(z_knots, bool)
    if not (z_knots[0] and z_knots[-1]):
        raise ValueError("the first and last control points must be height knots")
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ctrl[:, :2], axis=0), axis=1))])
    spl = make_interp_spline(chord, ctrl[:, :2], k=3, bc_type="natural")
    n_fine = int(np.ceil(chord[-1] / step_mm)) * 20 + 1
    fine_u = np.linspace(0.0, chord[-1], n_fine)
    xy = spl(fine_u)
    s_xy = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    knot_sxy = np.interp(chord, fine_u, s_xy)
    slopes = None if z_slopes is None else np.asarray(z_slopes, float)[z_knots]
    z = height_profile(s_xy, knot_sxy[z_knots], ctrl[z_knots, 2], slopes)
    fine = np.column_stack([xy, z])
    if offset is not None:
        fine = fine + offset(s_xy, float(s_xy[-1]))
    fine_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fine, axis=0), axis=1))])
    n_seg = max(2, int(np.ceil(fine_s[-1] / step_mm)))
    s = np.linspace(0.0, fine_s[-1], n_seg + 1)
    pts = np.column_stack([np.interp(s, fine_s, fine[:, k]) for k in range(3)])
    d = np.gradient(fine, fine_s, axis=0)
    tang = np.column_stack([np.interp(s, fine_s, d[:, k]) for k in range(3)])
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    s_true = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    knot_s = np.interp(chord, fine_u, fine_s) * (s_true[-1] / fine_s[-1])
    return Centerline(points=pts, s=s_true, tangents=tang, knot_s=knot_s)


def polyline_tangents(points: Points) -> np.ndarray:
    """(M, 3) unit tangents of a dense polyline (central differences, one-sided at the ends)."""
    d = np.gradient(points, axis=0)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def rotation_minimizing_frames(points: Points, tangents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normals and binormals along a polyline by the double-reflection method (Wang et al. 2008).

    Args:
        points: (M, 3) polyline. tangents: (M, 3) unit tangents.

    Returns:
        (N, B): (M, 3) unit normals and binormals, with (T, N, B) right-handed at each sample.
    """
    t = np.asarray(tangents, float)
    x = np.asarray(points, float)
    m = len(x)
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n0 = ref - (ref @ t[0]) * t[0]
    n0 /= np.linalg.norm(n0)
    out = np.empty((m, 3))
    out[0] = n0
    xl, tl = x.tolist(), t.tolist()
    nx, ny, nz = n0
    for i in range(m - 1):
        (px, py, pz), (qx, qy, qz) = xl[i], xl[i + 1]
        v1x, v1y, v1z = qx - px, qy - py, qz - pz
        c1 = v1x * v1x + v1y * v1y + v1z * v1z
        if c1 < 1e-18:
            out[i + 1] = (nx, ny, nz)
            continue
        (tx, ty, tz), (ux, uy, uz) = tl[i], tl[i + 1]
        k = 2.0 / c1 * (v1x * nx + v1y * ny + v1z * nz)
        rx, ry, rz = nx - k * v1x, ny - k * v1y, nz - k * v1z
        k = 2.0 / c1 * (v1x * tx + v1y * ty + v1z * tz)
        tlx, tly, tlz = tx - k * v1x, ty - k * v1y, tz - k * v1z
        v2x, v2y, v2z = ux - tlx, uy - tly, uz - tlz
        c2 = v2x * v2x + v2y * v2y + v2z * v2z
        if c2 > 1e-18:
            k = 2.0 / c2 * (v2x * rx + v2y * ry + v2z * rz)
            rx, ry, rz = rx - k * v2x, ry - k * v2y, rz - k * v2z
        # re-orthogonalise against the tangent (keeps round-off from accumulating)
        k = rx * ux + ry * uy + rz * uz
        rx, ry, rz = rx - k * ux, ry - k * uy, rz - k * uz
        nrm = math.sqrt(rx * rx + ry * ry + rz * rz)
        nx, ny, nz = rx / nrm, ry / nrm, rz / nrm
        out[i + 1] = (nx, ny, nz)
    b = np.cross(t, out)
    return out, b


def tube_meshes(points: Points, radius: float, segments: int) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The clip's surface: a tube of ``radius`` around the polyline, and its two flat end caps.

    Args:
        points: (M, 3) dense centerline (template frame, mm).
        radius: Tube radius (mm).
        segments: Vertices per ring.

    Returns:
        (side, caps): the tube wall (ring ``i`` holds vertices ``i*segments ...``) and the caps.
    """
    t = polyline_tangents(points)
    n, b = rotation_minimizing_frames(points, t)
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ca, sa = np.cos(a), np.sin(a)
    rings = points[:, None, :] + radius * (ca[None, :, None] * n[:, None, :] + sa[None, :, None] * b[:, None, :])
    m = len(points)
    v = rings.reshape(-1, 3)
    i = np.arange(m - 1)[:, None] * segments
    j = np.arange(segments)[None, :]
    j1 = (j + 1) % segments
    p00, p01, p10, p11 = i + j, i + j1, i + segments + j, i + segments + j1
    # (T, N, B) is right-handed, so (p00, p01, p11) winds outward.
    f = np.concatenate([np.stack([p00, p01, p11], -1).reshape(-1, 3), np.stack([p00, p11, p10], -1).reshape(-1, 3)])
    side = _mesh(v, f)
    # caps: fans about the end centres, facing away from the tube
    cv = np.vstack([rings[0], rings[-1], points[0], points[-1]])
    c0, c1 = 2 * segments, 2 * segments + 1
    jj = np.arange(segments)
    jn = (jj + 1) % segments
    cf = np.concatenate(
        [
            np.column_stack([np.full(segments, c0), jn, jj]),
            np.column_stack([np.full(segments, c1), segments + jj, segments + jn]),
        ]
    )
    return side, _mesh(cv, cf)
