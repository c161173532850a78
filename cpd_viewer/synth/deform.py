"""One fastener: its manufacturing variation, its free (theta = 0) assembly and its state at an angle.

Physics, simplified but consistent (template frame, mm):

* Assembly at theta = 0 (bolt just snug): the free clip (nominal control points + a smooth
  per-fastener perturbation + a free-height change) is placed (+-1 mm, +-1 deg), then lowered and
  tilted about the y axis until both toes touch the sloped rail foot (min centerline-to-plane
  distance = bar radius). The washer rests on the highest point of the inner legs' tops under it;
  the bolt head sits on the washer. The middle arch's free height is set so that its gap to the
  insulation block closes to ``arch_gap_at_max`` at the full angle (270 degrees is *defined* as the
  angle where the arch just touches the block).
* At angle theta the bolt sinks by ``t = pitch * theta / 360``: head, washer and the inner legs
  under the washer move down by ``t``; each spring arm bends like a beam pinned at its toe contact
  and clamped under the washer: ``w(u) = (3u - u^3)/2``, u = 0 at the contact, 1 at the washer
  (the tip beyond the contact rises a little); the arch goes from 1 at the washer to ``lambda`` at
  the apex (smoothstep). The toes slide up the foot slope slightly (contact kept exactly).
* Friction hysteresis: the arms sit ``h/2`` lower when loosening and ``h/2`` higher when tightening
  (a sin^2 bump between toe and washer, scaled by sin(pi * theta / 270)).
* If the arch would go below the block top (angle error past 270), it rests on it (gap 0).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import trimesh

from cpd_viewer.synth import geometry as g
from cpd_viewer.synth.config import FastenerConfig
from cpd_viewer.types import Points, Transform, invert_transform, make_transform, rotation_about, transform_points

DIRECTIONS: tuple[str, ...] = ("tighten", "loosen")
"""Bolt turning directions, as the labels store spells them."""

N_SHAPE_MODES = 4
"""Sine/cosine modes (along the clip's arc length) of the free-shape perturbation."""

_Z = np.array([0.0, 0.0, 1.0])


def _rz(deg: float) -> np.ndarray:
    return rotation_about(_Z, math.radians(deg))


@dataclass(frozen=True)
class FastenerVariation:
    """What makes one fastener differ from the nominal one (all drawn per fastener)."""

    shape_modes_mm: npt.NDArray[np.float64]
    """(N_SHAPE_MODES, 2, 3) sin/cos coefficients (x, y, z) of the smooth free-shape perturbation."""
    free_height_mm: float
    """Inner legs raised by this relative to the toes (mm)."""
    clip_dx_mm: float
    clip_dy_mm: float
    clip_yaw_deg: float
    rail_dy_mm: float
    rail_yaw_deg: float
    block_dx_mm: float
    block_yaw_deg: float
    """Block yaw relative to the rail's (degrees)."""
    block_gap_mm: float
    """Gap between the block and the rail foot edge (mm)."""
    block_height_mm: float
    """Added to the block's 20 mm height (mm)."""
    washer_dx_mm: float
    washer_dy_mm: float
    rod_radius_mm: float
    """The actual bar radius (mm)."""
    bolt_head_height_mm: float
    """The actual head height (mm)."""
    arch_lambda: float
    """Arch displacement / bolt travel."""
    arch_gap_at_max_mm: float
    """Arch gap left at the full angle (mm)."""
    hysteresis_mm: float
    """Arm height difference loosening vs tightening, mid-range (mm)."""
    preload_mm: float = 0.0
    """Clip deflection already present at 0 degrees (mm)."""

    @classmethod
    def draw(cls, rng: np.random.Generator, cfg: FastenerConfig) -> FastenerVariation:
        """Draw a fastener's variation from ``rng`` (the order of draws is part of the format)."""

        def u(tol: float) -> float:
            return float(rng.uniform(-tol, tol))

        modes = rng.normal(0.0, cfg.shape_variation_mm / math.sqrt(N_SHAPE_MODES), size=(N_SHAPE_MODES, 2, 3))
        return cls(
            shape_modes_mm=modes,
            free_height_mm=u(cfg.free_height_tol_mm),
            clip_dx_mm=u(cfg.placement_tol_mm),
            clip_dy_mm=u(cfg.placement_tol_mm),
            clip_yaw_deg=u(cfg.placement_tol_deg),
            rail_dy_mm=u(cfg.placement_tol_mm),
            rail_yaw_deg=u(cfg.placement_tol_deg) * 0.5,
            block_dx_mm=u(cfg.placement_tol_mm),
            block_yaw_deg=u(min(0.3, cfg.placement_tol_deg)),
            block_gap_mm=float(rng.uniform(0.0, 0.3)),
            block_height_mm=u(cfg.block_height_tol_mm),
            washer_dx_mm=u(cfg.washer_offset_tol_mm),
            washer_dy_mm=u(cfg.washer_offset_tol_mm),
            rod_radius_mm=cfg.rod_radius_mm + u(cfg.rod_radius_tol_mm),
            bolt_head_height_mm=cfg.head_height_mm + u(cfg.bolt_head_height_tol_mm),
            arch_lambda=float(rng.uniform(*cfg.arch_lambda_range)),
            arch_gap_at_max_mm=float(rng.uniform(*cfg.arch_gap_at_max_range_mm)),
            hysteresis_mm=float(rng.uniform(*cfg.hysteresis_range_mm)),
            preload_mm=float(rng.uniform(*cfg.preload_range_mm)),  # drawn last: older seeds keep the rest
        )

    @classmethod
    def nominal(cls, cfg: FastenerConfig) -> FastenerVariation:
        """No variation: every value at its nominal (mid-range) value."""
        mid = lambda r: 0.5 * (r[0] + r[1])  # noqa: E731
        return cls(
            shape_modes_mm=np.zeros((N_SHAPE_MODES, 2, 3)),
            free_height_mm=0.0,
            clip_dx_mm=0.0,
            clip_dy_mm=0.0,
            clip_yaw_deg=0.0,
            rail_dy_mm=0.0,
            rail_yaw_deg=0.0,
            block_dx_mm=0.0,
            block_yaw_deg=0.0,
            block_gap_mm=0.0,
            block_height_mm=0.0,
            washer_dx_mm=0.0,
            washer_dy_mm=0.0,
            rod_radius_mm=cfg.rod_radius_mm,
            bolt_head_height_mm=cfg.head_height_mm,
            arch_lambda=mid(cfg.arch_lambda_range),
            arch_gap_at_max_mm=mid(cfg.arch_gap_at_max_range_mm),
            hysteresis_mm=mid(cfg.hysteresis_range_mm),
            preload_mm=mid(cfg.preload_range_mm),
        )

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["shape_modes_mm"] = np.asarray(self.shape_modes_mm).tolist()
        return d


@dataclass(frozen=True)
class Plane:
    """A plane ``n . p = d`` (unit ``n``), template frame, mm."""

    normal: npt.NDArray[np.float64]
    offset: float

    def distance(self, p: Points) -> np.ndarray:
        """(N,) signed distances (positive on the normal's side)."""
        return np.asarray(p) @ self.normal - self.offset


@dataclass(frozen=True)
class FastenerState:
    """The fastener at one bolt angle: what the renderer draws, and its truth."""

    true_angle_deg: float
    direction: str
    bolt_travel_mm: float
    """t = pitch * angle / 360 (mm; negative for a true angle below 0: washer lifted off)."""
    arch_gap_mm: float
    """Smallest vertical gap between the middle arch's underside and the block top (mm)."""
    centerline: Points
    """(M, 3) deformed clip centerline, template frame."""
    rod_radius_mm: float
    washer_bottom_z: float
    bolt_top_z: float
    """Height of the bolt head's flat top (template frame; the plane is z = this)."""
    meshes: dict[str, list[trimesh.Trimesh]] = field(repr=False)
    """Part name (``geometry.PARTS``) -> meshes, template frame."""


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class _Sections:
    """Index landmarks along the dense centerline (left half uses s, right half uses L - s)."""

    apex: int
    contact: tuple[int, int]
    washer: tuple[tuple[int, int], tuple[int, int]]
    """(first, last) sample under the washer for the left and right inner leg."""


class Fastener:
    """A WJ-8 fastener with its variation drawn, assembled at theta = 0 (template frame, mm).

    Build with :func:`cpd_viewer.synth.make_fastener`; :meth:`state` gives it at any angle.
    """

    def __init__(self, cfg: FastenerConfig, variation: FastenerVariation, fastener_id: int = 0) -> None:
        self.cfg = cfg
        self.variation = variation
        self.fastener_id = int(fastener_id)
        v = variation
        r = v.rod_radius_mm
        # --- placed parts -----------------------------------------------------------------------
        self.T_template_rail: Transform = make_transform(_rz(v.rail_yaw_deg), [0.0, v.rail_dy_mm, 0.0])
        n_local = np.array([0.0, -g.RAIL_FOOT_SLOPE, 1.0]) / math.hypot(g.RAIL_FOOT_SLOPE, 1.0)
        n = self.T_template_rail[:3, :3] @ n_local
        p0 = transform_points(self.T_template_rail, np.array([[0.0, g.RAIL_FOOT_EDGE_Y, g.RAIL_FOOT_EDGE_TOP_Z]]))[0]
        self.foot_plane = Plane(n, float(n @ p0))
        up_slope = np.array([0.0, 1.0, g.RAIL_FOOT_SLOPE]) / math.hypot(1.0, g.RAIL_FOOT_SLOPE)
        self._slide_dir = self.T_template_rail[:3, :3] @ up_slope
        self.T_template_block = self._place_block()
        self.block_top_z = g.BLOCK_MAX[2] + v.block_height_mm
        # A flange is part of the bolt: centred on its axis. A separate washer sits in its clearance.
        self.washer_center = np.zeros(2) if cfg.washer == "flange" else np.array([v.washer_dx_mm, v.washer_dy_mm])
        # --- the free clip ----------------------------------------------------------------------
        t_max = cfg.max_travel_mm
        self.free_gap_mm = v.arch_lambda * (t_max + v.preload_mm) + v.arch_gap_at_max_mm
        """Arch gap at theta = 0 (mm)."""
        arch_z = self.block_top_z + self.free_gap_mm + r
        ctrl, z_knots, z_slopes, self._ctrl_idx = g.clip_control_points(arch_z, cfg.clip_layout)
        cl = g.clip_centerline(ctrl, z_knots, cfg.centerline_step_mm, self._offset(ctrl), z_slopes)
        T_template_clip = make_transform(_rz(v.clip_yaw_deg), [v.clip_dx_mm, v.clip_dy_mm, 0.0])
        pts = transform_points(T_template_clip, cl.points)
        self.s = cl.s
        if cl.knot_s is None:  # clip_centerline always records where its knots are
            raise RuntimeError("clip_centerline returned no knot positions")
        self._apex_guess = int(np.argmin(np.abs(cl.s - cl.knot_s[self._ctrl_idx["apex"]])))
        pts = self._seat_toes(pts)
        self.sections = self._find_sections(pts)
        pts = self._set_arch_height(pts)
        self.free_centerline: Points = pts
        """(M, 3) the clip's centerline at theta = 0, template frame."""
        tops = self._leg_tops(pts)
        self.washer_bottom_z0 = float(tops.max())
        """Washer bottom height at theta = 0 (on the highest inner-leg top under it)."""
        self.bolt_top_z0 = self.washer_bottom_z0 + cfg.washer_thickness_mm + v.bolt_head_height_mm
        self.static_meshes = self._static_meshes()

    # --- assembly ---------------------------------------------------------------------------------

    def _place_block(self) -> Transform:
        v = self.variation
        c = np.array([0.5 * (g.BLOCK_MIN[0] + g.BLOCK_MAX[0]), 0.5 * (g.BLOCK_MIN[1] + g.BLOCK_MAX[1]), 0.0])
        R = _rz(v.rail_yaw_deg + v.block_yaw_deg)
        T = make_transform(R, c + np.array([v.block_dx_mm, 0.0, 0.0]) - R @ c)
        # Push it against the rail foot edge, leaving block_gap_mm.
        face = np.array([[g.BLOCK_MIN[0], g.BLOCK_MAX[1], 0.0], [g.BLOCK_MAX[0], g.BLOCK_MAX[1], 0.0]])  # its +y face
        corners = transform_points(T, face)
        edge_n = self.T_template_rail[:3, :3] @ np.array([0.0, 1.0, 0.0])
        edge_p = transform_points(self.T_template_rail, np.array([[0.0, g.RAIL_FOOT_EDGE_Y, 0.0]]))[0]
        into_rail = (corners - edge_p) @ edge_n
        shift = -(into_rail.max() + v.block_gap_mm) / edge_n[1]
        T[1, 3] += shift
        return T

    def _offset(self, ctrl: Points) -> Callable[[np.ndarray, float], np.ndarray]:
        """The smooth per-fastener perturbation of the free centerline, as ``offset(s, L)``.

        Sine/cosine modes along the arc length (wavelengths >= L/2), plus the free-height change:
        the inner legs and arch raised by ``free_height_mm`` relative to the toes, ramping in
        (smootherstep) over the spring arms and rear arcs.
        """
        v = self.variation
        chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ctrl[:, :2], axis=0), axis=1))])
        leg_frac = chord[self._ctrl_idx["leg_L"]] / chord[-1]
        modes = np.asarray(v.shape_modes_mm)
        k = np.arange(1, N_SHAPE_MODES + 1)[:, None]

        def offset(s: np.ndarray, L: float) -> np.ndarray:
            ph = np.pi * k * s[None, :] / L  # (K, n)
            d = np.einsum("kn,kd->nd", np.sin(ph), modes[:, 0]) + np.einsum("kn,kd->nd", np.cos(ph), modes[:, 1])
            d_end = np.minimum(s, L - s) / L
            d[:, 2] += v.free_height_mm * g.smootherstep(d_end / leg_frac)
            return d

        return offset

    def _toe_sections(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        step = self.cfg.centerline_step_mm
        m = max(4, int(35.0 / step))
        return np.arange(0, m), np.arange(n - m, n)

    def _toe_contact(self, pts: Points, idx: np.ndarray) -> tuple[int, float]:
        d = self.foot_plane.distance(pts[idx])
        j = int(np.argmin(d))
        return int(idx[j]), float(d[j] - self.variation.rod_radius_mm)

    def _seat_toes(self, pts: Points) -> Points:
        """Lower and tilt (about the template y axis) the clip until both toes touch the foot."""
        nz = self.foot_plane.normal[2]
        a, b = self._toe_sections(len(pts))
        for _ in range(4):
            (ia, ea), (ib, eb) = self._toe_contact(pts, a), self._toe_contact(pts, b)
            xa, xb = pts[ia, 0], pts[ib, 0]
            # z -> z + dz - beta * x (small rotation about y): solve for both toes
            A = np.array([[1.0, -xa], [1.0, -xb]])
            dz, beta = np.linalg.solve(A, [-ea / nz, -eb / nz])
            R = rotation_about([0.0, 1.0, 0.0], beta)
            pts = pts @ R.T + np.array([0.0, 0.0, dz])
            if max(abs(ea), abs(eb)) < 1e-6:
                break
        return pts

    def _find_sections(self, pts: Points) -> _Sections:
        m = len(pts)
        apex = self._apex_guess
        rxy = np.linalg.norm(pts[:, :2] - self.washer_center, axis=1)
        under = rxy <= self.cfg.washer_outer_radius_mm + 1.0
        left = np.flatnonzero(under[:apex])
        right = np.flatnonzero(under[apex:]) + apex
        if len(left) == 0 or len(right) == 0:
            raise ValueError("synth: the clip's inner legs are not under the washer (placement too far off)")
        a, b = self._toe_sections(m)
        ca, _ = self._toe_contact(pts, a)
        cb, _ = self._toe_contact(pts, b)
        washer = ((int(left[0]), int(left[-1])), (int(right[0]), int(right[-1])))
        return _Sections(apex=apex, contact=(ca, cb), washer=washer)

    def _arc_from_toe(self) -> tuple[np.ndarray, np.ndarray]:
        """(s_left, s_right): arc length measured from the left toe and from the right toe."""
        return self.s, self.s[-1] - self.s

    def _half_masks(self) -> tuple[np.ndarray, np.ndarray]:
        m = len(self.s)
        left = np.arange(m) <= self.sections.apex
        return left, ~left

    def _profiles(self, lam: float) -> dict[str, np.ndarray]:
        """Weights along the centerline: bending w, hysteresis bump, toe slide, arch adjust."""
        sec = self.sections
        sl, sr = self._arc_from_toe()
        w = np.ones(len(self.s))
        bump = np.zeros(len(self.s))
        slide = np.zeros(len(self.s))
        arch = np.zeros(len(self.s))
        left, right = self._half_masks()
        s_apex_l, s_apex_r = sl[sec.apex], sr[sec.apex]
        for half, s, contact, (w0, w1), s_apex in (
            (left, sl, sec.contact[0], sec.washer[0], s_apex_l),
            (right, sr, sec.contact[1], sec.washer[1][::-1], s_apex_r),
        ):
            s_c, s_ws, s_we = s[contact], s[w0], s[w1]
            arm = half & (s <= s_ws)
            u = (s[arm] - s_c) / (s_ws - s_c)
            w[arm] = 0.5 * (3.0 * u - u**3)
            bump[arm] = np.where(u > 0, np.sin(np.pi * np.clip(u, 0, 1)) ** 2, 0.0)
            slide[arm] = 1.0 - w[arm]
            front = half & (s >= s_we)
            ua = (s[front] - s_we) / (s_apex - s_we)
            sm = _smoothstep(ua)
            w[front] = 1.0 + (lam - 1.0) * sm
            arch[front] = sm
        return {"w": w, "bump": bump, "slide": slide, "arch": arch}

    def _lowest_points(self, pts: Points, r: float) -> tuple[np.ndarray, np.ndarray]:
        """Lowest point of each ring: (M, 3) positions and (M,) heights."""
        t = g.polyline_tangents(pts)
        up = _Z[None, :] - t[:, 2:3] * t
        nrm = np.linalg.norm(up, axis=1, keepdims=True)
        up = up / np.maximum(nrm, 1e-12)
        low = pts - r * up
        return low, low[:, 2]

    def arch_gap(self, pts: Points, *, arch_only: bool = False) -> float:
        """Smallest vertical gap from the clip's underside to the block top (mm); +inf if no part
        of it is over the block.

        Args:
            pts: (M, 3) centerline (template frame).
            arch_only: Only the middle arch proper (the half of each front section nearest the
                apex); else everything between the washer rims (legs over the block included).
        """
        sec = self.sections
        lo, hi = sec.washer[0][1], sec.washer[1][0]
        low, z = self._lowest_points(pts[lo : hi + 1], self.variation.rod_radius_mm)
        p_block = transform_points(invert_transform(self.T_template_block), low)
        over = (
            (p_block[:, 0] >= g.BLOCK_MIN[0])
            & (p_block[:, 0] <= g.BLOCK_MAX[0])
            & (p_block[:, 1] >= g.BLOCK_MIN[1])
            & (p_block[:, 1] <= g.BLOCK_MAX[1])
        )
        if arch_only:
            over &= self._profiles(1.0)["arch"][lo : hi + 1] >= 0.5
        if not over.any():
            return math.inf
        return float((z[over] - self.block_top_z).min())

    def _set_arch_height(self, pts: Points) -> Points:
        """Raise/lower the middle arch so its free gap is ``free_gap_mm``; check it is the part of
        the clip closest to the block (the inner legs must clear it at every angle)."""
        prof = self._profiles(1.0)
        for _ in range(8):
            err = self.free_gap_mm - self.arch_gap(pts, arch_only=True)
            if not math.isfinite(err):
                raise ValueError("synth: the middle arch is not over the insulation block (placement too far off)")
            pts = pts.copy()
            pts[:, 2] += err * prof["arch"]
            if abs(err) < 1e-7:
                break
        legs = self.arch_gap(pts)
        if legs < self.free_gap_mm - 0.1:
            raise ValueError(
                f"synth: this fastener's inner legs come within {legs:.2f} mm of the insulation block, closer "
                f"than its arch ({self.free_gap_mm:.2f} mm); reduce shape_variation_mm or free_height_tol_mm"
            )
        return pts

    def _leg_tops(self, pts: Points) -> np.ndarray:
        """Tube-top heights of the centerline samples under the washer annulus."""
        t = g.polyline_tangents(pts)
        top = pts[:, 2] + self.variation.rod_radius_mm * np.sqrt(np.clip(1.0 - t[:, 2] ** 2, 0.0, 1.0))
        rxy = np.linalg.norm(pts[:, :2] - self.washer_center, axis=1)
        sel = (rxy >= self.cfg.washer_inner_radius_mm) & (rxy <= self.cfg.washer_outer_radius_mm)
        return top[sel]

    def _static_meshes(self) -> dict[str, list[trimesh.Trimesh]]:
        Tr = self.T_template_rail
        L = g.RAIL_HALF_LENGTH_MM
        rail = [g.transformed(g.prism_x_mesh(p, -L, L), Tr) for p in g.rail_pieces_yz()]
        pad_box = g.box_mesh([-L, g.RAIL_FOOT_EDGE_Y, 0.0], [L, g.RAIL_FOOT_FAR_Y, g.RAIL_PAD_TOP_Z])
        rail_pad = g.transformed(pad_box, Tr)
        block_hi = np.array(g.BLOCK_MAX)
        block_hi[2] = self.block_top_z
        block = g.transformed(g.box_mesh(g.BLOCK_MIN, block_hi), self.T_template_block)
        pmin, pmax = np.array(g.PLATE_MIN), np.array(g.PLATE_MAX)
        pad = g.box_mesh(pmin + [2.0, 2.0, g.SLAB_TOP_Z - pmin[2]], pmax - [2.0, 2.0, pmax[2] - pmin[2]])
        return {
            "slab": [g.plane_patch_mesh(g.SLAB_TOP_Z, 600.0)],
            "plate_pad": [pad],
            "base_plate": [g.box_mesh(pmin, pmax)],
            "rail_pad": [rail_pad],
            "rail": rail,
            "insulation_block": [block],
        }

    def _bolt_meshes(self, washer_bottom: float, bolt_top: float) -> dict[str, list[trimesh.Trimesh]]:
        """The head (round or hex) and the washer (separate) or flange (part of the bolt)."""
        cfg = self.cfg
        z_head = washer_bottom + cfg.washer_thickness_mm
        if cfg.head_shape == "hex":
            head = g.hex_head_mesh(cfg.head_radius_mm, z_head, bolt_top, cfg.head_chamfer_deg)
        else:
            head = g.cylinder_mesh(cfg.head_radius_mm, z_head, bolt_top)
        if cfg.washer == "flange":
            flange = g.cylinder_mesh(cfg.washer_outer_radius_mm, washer_bottom, z_head + 0.01)
            return {"bolt": [head, flange]}
        washer = g.annulus_mesh(cfg.washer_inner_radius_mm, cfg.washer_outer_radius_mm, washer_bottom, z_head)
        washer.apply_translation([self.washer_center[0], self.washer_center[1], 0.0])
        return {"washer": [washer], "bolt": [head]}

    # --- the state at an angle --------------------------------------------------------------------

    def travel(self, angle_deg: float) -> float:
        """Bolt travel (mm) at ``angle_deg``."""
        return self.cfg.thread_pitch_mm * angle_deg / 360.0

    def state(self, true_angle_deg: float, direction: str = "tighten", *, meshes: bool = True) -> FastenerState:
        """The fastener with its bolt turned to ``true_angle_deg`` (0 = snug, 270 = fully tight).

        Args:
            true_angle_deg: The physical bolt angle (may be slightly outside [0, 270]).
            direction: 'tighten' or 'loosen' (friction hysteresis).
            meshes: Also build the part meshes (False: centerline and truth only, faster).
        """
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        v, cfg = self.variation, self.cfg
        r = v.rod_radius_mm
        t = self.travel(true_angle_deg)
        tc = max(t + v.preload_mm, 0.0)  # the clip's deflection under the washer
        frac = min(max(true_angle_deg / cfg.max_angle_deg, 0.0), 1.0)
        h = 0.5 * v.hysteresis_mm * math.sin(math.pi * frac) * (1.0 if direction == "loosen" else -1.0)
        lam = v.arch_lambda
        pts = self.free_centerline
        for _ in range(12):
            prof = self._profiles(lam)
            pts = self.free_centerline.copy()
            pts[:, 2] -= prof["w"] * tc + h * prof["bump"]
            pts += (cfg.toe_slide_per_mm * tc * prof["slide"])[:, None] * self._slide_dir[None, :]
            # keep both toes exactly on the foot (the beam shape moves the contact a little)
            nz = self.foot_plane.normal[2]
            left, right = self._half_masks()
            a_idx, b_idx = self._toe_sections(len(pts))
            for half, idx in ((left, a_idx), (right, b_idx)):
                _, e = self._toe_contact(pts, idx)
                pts[half, 2] -= (e / nz) * np.clip(prof["slide"][half], 0.0, None)
            gap = self.arch_gap(pts)
            if tc <= 0 or (gap >= -1e-9 and lam == v.arch_lambda) or abs(gap) < 1e-7:
                break
            lam = lam + gap / tc  # the arch rests on the block
        gap = max(self.arch_gap(pts), 0.0)
        washer_bottom = self.washer_bottom_z0 - t - v.preload_mm
        bolt_top = self.bolt_top_z0 - t - v.preload_mm
        out_meshes: dict[str, list[trimesh.Trimesh]] = {}
        if meshes:
            side, caps = g.tube_meshes(pts, r, cfg.tube_segments)
            out_meshes = {
                **self.static_meshes,
                **self._bolt_meshes(washer_bottom, bolt_top),
                "rod": [side],
                "rod_end": [caps],
            }
        return FastenerState(
            true_angle_deg=float(true_angle_deg),
            direction=direction,
            bolt_travel_mm=float(t),
            arch_gap_mm=float(gap),
            centerline=pts,
            rod_radius_mm=r,
            washer_bottom_z=float(washer_bottom),
            bolt_top_z=float(bolt_top),
            meshes=out_meshes,
        )
