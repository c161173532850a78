"""Frozen configs of the synthetic WJ-8 scanner: the fastener (geometry, variation) and the camera.

Lengths are millimetres, angles degrees. Ranges are ``(low, high)`` tuples sampled uniformly.
``asdict(cfg)`` is JSON-serialisable; the ``synth`` command writes it beside its output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def _range(name: str, r: tuple[float, float], *, lo: float = 0.0) -> None:
    if len(r) != 2 or not (lo <= r[0] <= r[1]):
        raise ValueError(f"{name} must be (low, high) with {lo} <= low <= high, got {r}")


def _nonneg(name: str, v: float) -> None:
    if not v >= 0:
        raise ValueError(f"{name} must be >= 0, got {v}")


@dataclass(frozen=True)
class FastenerConfig:
    """One WJ-8 fastener: nominal geometry, how it deforms, how fasteners differ from each other."""

    head_shape: str = "round"
    """Bolt head: 'round' (the WJ-8's screw-spike head: a cylinder with a flat top) or 'hex'
    (a hexagon head with a conical top chamfer, ``head_chamfer_deg``)."""

    head_radius_mm: float = 18.0
    """Round head: its radius. Hex head: half its width across flats (mm)."""

    head_height_mm: float = 14.0
    """Nominal head height above the washer or flange (mm)."""

    head_chamfer_deg: float = 30.0
    """Hex head: chamfer angle of its top edge from the top face (ISO 4014 style, 30); 0 = none.
    The flat top is then a disk of 0.95 x the half width across flats."""

    washer: str = "separate"
    """'separate': a flat washer between the head and the clip; 'flange': a flange integrated
    with the head (one rigid part, the head's own bearing face; no separate washer)."""

    washer_outer_radius_mm: float = 26.0
    """Outer radius of the washer or of the flange (mm)."""

    washer_inner_radius_mm: float = 12.5
    """Inner radius of the washer (its hole; the flange's shank clearance) (mm)."""

    washer_thickness_mm: float = 4.0
    """Thickness of the washer or flange (mm)."""

    clip_layout: str = "w1"
    """Plan-view layout of the spring clip: 'w1' (the WJ-8's W1 clip) or 'w2' (another omega clip:
    legs wider apart, a larger middle arch, shorter arms); ``geometry.CLIP_LAYOUTS``."""

    rod_radius_mm: float = 6.5
    """Nominal radius of the W1 clip's bar (mm); suppliers give the bar as 13-14 mm."""

    rod_radius_tol_mm: float = 0.1
    """Per-fastener bar radius is nominal + U(-tol, tol) (mm)."""

    thread_pitch_mm: float = 3.0
    """Screw-spike thread pitch (mm per turn): bolt travel = pitch * angle / 360."""

    max_angle_deg: float = 270.0
    """The fully tight angle: the middle arch just touches the insulation block here."""

    angle_error_deg: float = 2.25
    """Setting error of each state: true angle = nominal + U(-e, e) degrees (torque tolerance,
    +-5 % of a 45 degree step). The label stays the nominal state."""

    arch_lambda_range: tuple[float, float] = (1.0, 1.1)
    """The middle arch moves down by lambda * travel; lambda per fastener from this range."""

    arch_gap_at_max_range_mm: tuple[float, float] = (0.0, 0.05)
    """Arch gap left at ``max_angle_deg`` per fastener (mm); the free gap is built to close to it.
    The paper defines 270 degrees as "the middle of the elastic rod just touches the insulation
    block", so what is left is contact plus the setting error: 0-0.05 mm."""

    shape_variation_mm: float = 0.05
    """RMS (per axis) of the smooth per-fastener perturbation of the clip's free centerline (mm).
    No public tolerance data exist; with 0.3 mm no feature set (ours or the paper's) generalised
    below ~0.4 states, while the paper reports 0.22 on real clips, so real clips must be more
    alike in the shape modes that mimic bending. The sensitivity is in the README."""

    free_height_tol_mm: float = 0.3
    """The clip's free height (inner legs relative to the toes) varies by U(-tol, tol) (mm)."""

    placement_tol_mm: float = 1.0
    """Clip, insulation block and rail are placed within +-this of nominal in x/y (mm)."""

    placement_tol_deg: float = 1.0
    """... and within +-this in yaw (degrees); the block follows the rail's yaw to +-0.3."""

    block_height_tol_mm: float = 0.2
    """Insulation block height varies by U(-tol, tol) (mm)."""

    washer_offset_tol_mm: float = 0.4
    """The washer sits off the bolt axis by up to this in x and y (clearance of its hole), mm."""

    bolt_head_height_tol_mm: float = 0.2
    """Screw-spike head height (14 mm nominal) varies by U(-tol, tol) (mm)."""

    preload_range_mm: tuple[float, float] = (0.0, 0.0)
    """Clip deflection already present at 0 degrees (mm, per fastener): the bolt's snug position
    presses the clip by this before the first 45 degrees. The free gap is built so the arch still
    closes at ``max_angle_deg``."""

    hysteresis_range_mm: tuple[float, float] = (0.03, 0.1)
    """Friction hysteresis per fastener (mm): at the same angle the spring arms sit this much
    lower when loosening than when tightening (largest mid-range, zero at 0 and max angle)."""

    toe_slide_per_mm: float = 0.05
    """The toes slide up the rail-foot slope by this much per mm of bolt travel (contact kept)."""

    tube_segments: int = 64
    """Vertices per ring of the clip's tube mesh. The facet sagitta r(1 - cos(pi/n)) is 0.008 mm
    at 64; rod hits are refined onto the exact tube anyway."""

    centerline_step_mm: float = 0.5
    """Arc-length spacing of the dense centerline (the truth polyline and the tube's rings), mm."""

    def __post_init__(self) -> None:
        if self.head_shape not in ("round", "hex"):
            raise ValueError(f"head_shape must be 'round' or 'hex', got {self.head_shape!r}")
        if self.washer not in ("separate", "flange"):
            raise ValueError(f"washer must be 'separate' or 'flange', got {self.washer!r}")
        from cpd_viewer.synth.geometry import CLIP_LAYOUTS

        if self.clip_layout not in CLIP_LAYOUTS:
            raise ValueError(f"clip_layout must be one of {', '.join(CLIP_LAYOUTS)}, got {self.clip_layout!r}")
        if not 0 <= self.head_chamfer_deg < 60:
            raise ValueError(f"head_chamfer_deg must be in [0, 60), got {self.head_chamfer_deg}")
        if not 0 < self.washer_inner_radius_mm < self.head_radius_mm < self.washer_outer_radius_mm + 3.0:
            raise ValueError("need 0 < washer_inner_radius_mm < head_radius_mm < washer_outer_radius_mm + 3")
        corner = self.head_radius_mm / math.cos(math.pi / 6) if self.head_shape == "hex" else self.head_radius_mm
        if corner > 35.0 or self.washer_outer_radius_mm > 35.0:
            raise ValueError("the head and washer must fit between the clip's arms (radius <= 35 mm)")
        for name in (
            "rod_radius_mm",
            "thread_pitch_mm",
            "max_angle_deg",
            "centerline_step_mm",
            "head_height_mm",
            "washer_thickness_mm",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "rod_radius_tol_mm",
            "angle_error_deg",
            "shape_variation_mm",
            "free_height_tol_mm",
            "placement_tol_mm",
            "placement_tol_deg",
            "block_height_tol_mm",
            "washer_offset_tol_mm",
            "bolt_head_height_tol_mm",
            "toe_slide_per_mm",
        ):
            _nonneg(name, getattr(self, name))
        if self.rod_radius_tol_mm >= self.rod_radius_mm:
            raise ValueError("rod_radius_tol_mm must be smaller than rod_radius_mm")
        _range("arch_lambda_range", self.arch_lambda_range, lo=0.5)
        if self.arch_lambda_range[1] > 2.0:
            raise ValueError(f"arch_lambda_range must lie within [0.5, 2], got {self.arch_lambda_range}")
        _range("arch_gap_at_max_range_mm", self.arch_gap_at_max_range_mm)
        _range("hysteresis_range_mm", self.hysteresis_range_mm)
        _range("preload_range_mm", self.preload_range_mm)
        if self.preload_range_mm[1] > 1.0:
            raise ValueError(f"preload_range_mm must lie within [0, 1] mm, got {self.preload_range_mm}")
        if self.placement_tol_mm > 3 or self.placement_tol_deg > 3:
            raise ValueError("placement tolerances above 3 mm / 3 degrees break the fastener's assembly")
        if self.shape_variation_mm > 2:
            raise ValueError(f"shape_variation_mm must be <= 2, got {self.shape_variation_mm}")
        if self.tube_segments < 8:
            raise ValueError(f"tube_segments must be >= 8, got {self.tube_segments}")
        if self.centerline_step_mm > 5:
            raise ValueError(f"centerline_step_mm must be <= 5, got {self.centerline_step_mm}")

    @property
    def max_travel_mm(self) -> float:
        """Bolt travel at ``max_angle_deg`` (mm)."""
        return self.thread_pitch_mm * self.max_angle_deg / 360.0


@dataclass(frozen=True)
class ScannerConfig:
    """The structured-light camera: resolution, optics, projector, noise and artefacts."""

    scale: float = 1.0
    """Resolution factor: the image is round(1280 * scale) x round(1024 * scale) pixels over the
    same field of view (0.25 gives 320 x 256 for fast tests)."""

    width_px: int = 1280
    """Image width at scale 1 (pixels, along scan +x = along the rail)."""

    height_px: int = 1024
    """Image height at scale 1 (pixels, along scan +y)."""

    focal_px: float = 2500.0
    """Pinhole focal length at scale 1 (pixels): 1280 x 1024 px cover 307 x 246 mm at 600 mm."""

    standoff_mm: float = 600.0
    """Nominal distance from the camera to the base plate top along the optical axis (mm): the
    vehicle's mounting. The pipeline's template must use the same nominal pose
    (``scanner.nominal_T_scan_template(standoff_mm)``)."""

    projector_baseline_mm: float = 120.0
    """Projector offset from the camera along scan +x (mm). Points the projector cannot light
    (shadows) are missing. 0 puts it on the camera (no shadows)."""

    noise_sigma_range_mm: tuple[float, float] = (0.02, 0.04)
    """Per-scan depth noise sigma along the ray, U(low, high) (mm)."""

    dropout_start_deg: float = 70.0
    """Dropout begins where the incidence angle (camera or projector, from the surface normal)
    exceeds this (degrees)..."""

    dropout_full_deg: float = 88.0
    """... and reaches probability 1 here (quadratic in between)."""

    dropout_base: float = 0.001
    """Probability that any lit pixel is missing (decoding failures)."""

    flying_pixel_jump_mm: float = 2.0
    """A pixel next to a depth jump larger than this (mm, along the ray) is at a discontinuity."""

    flying_pixel_prob: float = 0.2
    """Probability that a discontinuity pixel returns a mixed depth (a flying pixel)."""

    outliers_per_megapixel: float = 20.0
    """Random outliers (depth off by up to +-30 mm) per million pixels."""

    pose_jitter_mm: float = 5.0
    """Fastener position off the nominal pose by U(-j, j) in template x, y, z (mm)."""

    pose_jitter_yaw_deg: float = 3.0
    """Yaw about the bolt axis off nominal by U(-j, j) (degrees)."""

    pose_jitter_tilt_deg: float = 1.0
    """Pitch and roll off nominal by U(-j, j) each (degrees)."""

    def __post_init__(self) -> None:
        if not 0.05 <= self.scale <= 4:
            raise ValueError(f"scale must be in [0.05, 4], got {self.scale}")
        if self.width_px < 8 or self.height_px < 8:
            raise ValueError(f"image must be at least 8 x 8 pixels, got {self.width_px} x {self.height_px}")
        if not 200.0 <= self.standoff_mm <= 2000.0:
            raise ValueError(f"standoff_mm must be in [200, 2000], got {self.standoff_mm}")
        if not self.focal_px > 0:
            raise ValueError(f"focal_px must be > 0, got {self.focal_px}")
        _range("noise_sigma_range_mm", self.noise_sigma_range_mm)
        if not 0 < self.dropout_start_deg < self.dropout_full_deg <= 90:
            raise ValueError(
                "need 0 < dropout_start_deg < dropout_full_deg <= 90, "
                f"got {self.dropout_start_deg}, {self.dropout_full_deg}"
            )
        for name in ("dropout_base", "flying_pixel_prob"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
        for name in (
            "projector_baseline_mm",
            "flying_pixel_jump_mm",
            "outliers_per_megapixel",
            "pose_jitter_mm",
            "pose_jitter_yaw_deg",
            "pose_jitter_tilt_deg",
        ):
            _nonneg(name, getattr(self, name))
        if self.pose_jitter_mm > 50 or self.pose_jitter_yaw_deg > 30 or self.pose_jitter_tilt_deg > 10:
            raise ValueError("pose jitter beyond 50 mm / 30 deg yaw / 10 deg tilt leaves the field of view")

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) in pixels at this scale."""
        return max(1, round(self.height_px * self.scale)), max(1, round(self.width_px * self.scale))

    @classmethod
    def ideal(cls, scale: float = 1.0) -> ScannerConfig:
        """No noise, no dropout, no outliers, no pose jitter (the template renderer uses it)."""
        return cls(
            scale=scale,
            noise_sigma_range_mm=(0.0, 0.0),
            dropout_base=0.0,
            dropout_start_deg=89.0,
            dropout_full_deg=90.0,
            flying_pixel_prob=0.0,
            outliers_per_megapixel=0.0,
            pose_jitter_mm=0.0,
            pose_jitter_yaw_deg=0.0,
            pose_jitter_tilt_deg=0.0,
        )
