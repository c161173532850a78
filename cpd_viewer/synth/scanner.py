"""Public API of the synthetic WJ-8 scanner: fasteners, scans with known truth, the paper's protocol.

    rng = np.random.default_rng(0)
    fastener = make_fastener(rng, FastenerConfig())
    s = scan_fastener(fastener, 135, "tighten", rng, ScannerConfig(scale=0.25))
    s.scan            # Scan: organized, mm, scan (camera) frame, NaN pixels dropped
    s.truth.arch_gap_mm, s.truth.T_scan_template, s.truth.centerline_scan

Everything is deterministic given the generators; :func:`scan_rng` derives the per-scan
generator the ``synth`` command uses from (seed, fastener, scan index).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cpd_viewer.scan import Scan
from cpd_viewer.synth.camera import RenderResult, render
from cpd_viewer.synth.config import FastenerConfig, ScannerConfig
from cpd_viewer.synth.deform import DIRECTIONS, Fastener, FastenerState, FastenerVariation
from cpd_viewer.types import Points, Transform, make_transform, rotation_about, transform_points

NOMINAL_T_SCAN_TEMPLATE: Transform = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 600.0], [0.0, 0.0, 0.0, 1.0]]
)
"""The camera 600 mm above the base plate top, looking down, image x along the rail."""


def nominal_T_scan_template(standoff_mm: float = 600.0) -> Transform:
    """The nominal pose for a camera ``standoff_mm`` above the base plate top, looking down."""
    T = NOMINAL_T_SCAN_TEMPLATE.copy()
    T[2, 3] = float(standoff_mm)
    return T


ANGLES_DEG: tuple[int, ...] = (0, 45, 90, 135, 180, 225, 270)
"""The paper's seven states: state q = angle / 45 + 1."""


def state_of(angle_deg: float) -> int:
    """State 1-7 of a nominal angle (0, 45, ..., 270 degrees)."""
    q = round(angle_deg / 45.0)
    if q not in range(7) or abs(angle_deg - 45.0 * q) > 1e-9:
        raise ValueError(f"angle {angle_deg} is not one of the seven states {ANGLES_DEG}")
    return q + 1


MAX_ASSEMBLY_ATTEMPTS = 20
"""Draws ``make_fastener`` makes before it gives up on a config whose fasteners do not assemble."""


def make_fastener(
    rng: np.random.Generator | None, cfg: FastenerConfig | None = None, *, fastener_id: int = 0
) -> Fastener:
    """A fastener with its manufacturing variation drawn from ``rng`` (None: the nominal one).

    A drawn variation that cannot be assembled (an inner leg nearer the block than the arch) is
    drawn again from the same ``rng``: deterministic, and a config whose fasteners always
    assemble draws exactly what it always did."""
    cfg = cfg or FastenerConfig()
    if rng is None:
        return Fastener(cfg, FastenerVariation.nominal(cfg), fastener_id)
    for attempt in range(MAX_ASSEMBLY_ATTEMPTS):
        try:  # wide tolerances can draw a clip that cannot be assembled: draw again, from the same rng
            return Fastener(cfg, FastenerVariation.draw(rng, cfg), fastener_id)
        except ValueError:
            if attempt == MAX_ASSEMBLY_ATTEMPTS - 1:
                raise
    raise AssertionError("unreachable")


def pose_jitter(rng: np.random.Generator, cfg: ScannerConfig) -> tuple[Transform, dict[str, float]]:
    """Draw ``T_nominal_template``: the fastener off its nominal pose, in the template frame.

    Returns:
        (T, params): the (4, 4) jitter and its parameters (dx_mm, dy_mm, dz_mm, yaw_deg,
        pitch_deg, roll_deg; rotation R = Rz(yaw) Ry(pitch) Rx(roll) about the bolt axis origin).
    """
    dx, dy, dz = rng.uniform(-cfg.pose_jitter_mm, cfg.pose_jitter_mm, 3) if cfg.pose_jitter_mm else (0.0, 0.0, 0.0)
    yaw = rng.uniform(-cfg.pose_jitter_yaw_deg, cfg.pose_jitter_yaw_deg) if cfg.pose_jitter_yaw_deg else 0.0
    tilt = cfg.pose_jitter_tilt_deg
    pitch, roll = rng.uniform(-tilt, tilt, 2) if tilt else (0.0, 0.0)
    R = (
        rotation_about([0, 0, 1], math.radians(yaw))
        @ rotation_about([0, 1, 0], math.radians(pitch))
        @ rotation_about([1, 0, 0], math.radians(roll))
    )
    params = {
        "dx_mm": float(dx),
        "dy_mm": float(dy),
        "dz_mm": float(dz),
        "yaw_deg": float(yaw),
        "pitch_deg": float(pitch),
        "roll_deg": float(roll),
    }
    return make_transform(R, [dx, dy, dz]), params


@dataclass(frozen=True)
class SynthTruth:
    """What is known about a synthetic scan (scan frame unless named otherwise; mm, degrees)."""

    fastener_id: int
    angle_deg: float
    """Nominal angle (the label)."""
    true_angle_deg: float
    """The angle the bolt was actually turned to (nominal + setting error)."""
    state: int
    """1-7 (angle / 45 + 1)."""
    direction: str
    """'tighten' or 'loosen'."""
    bolt_travel_mm: float
    """pitch * true angle / 360."""
    arch_gap_mm: float
    """Gap between the middle arch's underside and the insulation block top."""
    T_scan_template: Transform
    """(4, 4) true pose of the fastener (template frame -> scan frame)."""
    pose_jitter: dict[str, float]
    """The jitter off the nominal pose (template frame): dx/dy/dz_mm, yaw/pitch/roll_deg."""
    centerline_scan: Points
    """(M, 3) the clip's true centerline polyline (0.5 mm spacing)."""
    centerline_template: Points
    """(M, 3) the same in the template frame."""
    rod_radius_mm: float
    """The clip bar's true radius."""
    bolt_top_normal: npt.NDArray[np.float64]
    """(3,) unit normal of the bolt head's flat top, pointing to the camera (template +z)."""
    bolt_top_offset: float
    """``d`` of the bolt-top plane ``n . p + d = 0`` (scan frame)."""
    bolt_top_z_template: float
    """Height of the bolt top in the template frame."""
    noise_sigma_mm: float
    labels: npt.NDArray[np.uint8] = field(repr=False)
    """(H, W) part label per pixel (``geometry.PARTS``; 0 = no point)."""
    outliers: npt.NDArray[np.bool_] = field(repr=False)
    """(H, W) flying pixels and random outliers."""
    normals: npt.NDArray[np.float32] = field(repr=False)
    """(H, W, 3) true outward surface normals (NaN where no point)."""
    true_points: npt.NDArray[np.float32] = field(repr=False)
    """(H, W, 3) noise-free surface points (NaN where no point)."""
    render_stats: dict[str, int] = field(default_factory=dict)
    """Pixel counts of the renderer (hit, shadowed, dropped, flying, outliers, valid)."""
    timings_s: dict[str, float] = field(default_factory=dict)
    """Wall time per phase: 'state' (deformation + meshes), the renderer's phases, 'scan'."""

    def point_labels(self, scan: Scan) -> np.ndarray:
        """(N,) part label of each point of the organized ``scan``."""
        return self.labels.reshape(-1)[scan.pixel_index]

    def point_outliers(self, scan: Scan) -> np.ndarray:
        """(N,) outlier flag of each point of the organized ``scan``."""
        return self.outliers.reshape(-1)[scan.pixel_index]


@dataclass(frozen=True)
class SynthScan:
    """A synthetic scan and its truth."""

    scan: Scan
    """Organized scan, mm, scan frame (NaN pixels dropped; ``scan.to_organized()`` restores them)."""
    truth: SynthTruth
    grid: npt.NDArray[np.float64] = field(repr=False)
    """(H, W, 3) the organized points with NaN holes, as a camera delivers them."""


def scan_fastener(
    fastener: Fastener,
    angle_deg: float,
    direction: str,
    rng: np.random.Generator,
    scanner_cfg: ScannerConfig | None = None,
    *,
    true_angle_deg: float | None = None,
    T_scan_template: Transform | None = None,
) -> SynthScan:
    """Scan ``fastener`` with its bolt set to the nominal ``angle_deg`` from ``direction``.

    Args:
        fastener: From :func:`make_fastener`.
        angle_deg: Nominal state angle (0, 45, ..., 270).
        direction: 'tighten' or 'loosen'.
        rng: Draws, in order: the setting error (unless ``true_angle_deg`` is given), the pose
            jitter (unless ``T_scan_template`` is given), then the camera's noise and artefacts.
        scanner_cfg: Camera settings (default ``ScannerConfig()``).
        true_angle_deg: The physical angle, if already drawn (the protocol draws it once per
            state and direction, shared by the repeats).
        T_scan_template: A fixed pose instead of nominal + jitter.

    Returns:
        The organized scan (mm, camera frame) and its truth.
    """
    cfg = scanner_cfg or ScannerConfig()
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    state_q = state_of(angle_deg)
    if true_angle_deg is None:
        e = fastener.cfg.angle_error_deg
        true_angle_deg = float(angle_deg + (rng.uniform(-e, e) if e > 0 else 0.0))
    if T_scan_template is None:
        T_jit, jitter = pose_jitter(rng, cfg)
        T = nominal_T_scan_template(cfg.standoff_mm) @ T_jit
    else:
        T = np.asarray(T_scan_template, float)
        jitter = {}
    t0 = time.perf_counter()
    st: FastenerState = fastener.state(true_angle_deg, direction)
    t_state = time.perf_counter() - t0
    res: RenderResult = render(st.meshes, T, cfg, rng, rod_centerline=st.centerline, rod_radius_mm=st.rod_radius_mm)
    n_scan = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
    p_top = transform_points(T, np.array([[0.0, 0.0, st.bolt_top_z]]))[0]
    truth = SynthTruth(
        fastener_id=fastener.fastener_id,
        angle_deg=float(angle_deg),
        true_angle_deg=float(true_angle_deg),
        state=state_q,
        direction=direction,
        bolt_travel_mm=st.bolt_travel_mm,
        arch_gap_mm=st.arch_gap_mm,
        T_scan_template=T,
        pose_jitter=jitter,
        centerline_scan=transform_points(T, st.centerline),
        centerline_template=st.centerline,
        rod_radius_mm=st.rod_radius_mm,
        bolt_top_normal=n_scan,
        bolt_top_offset=float(-n_scan @ p_top),
        bolt_top_z_template=st.bolt_top_z,
        noise_sigma_mm=res.noise_sigma_mm,
        labels=res.labels,
        outliers=res.outliers,
        normals=res.normals,
        true_points=res.true_points,
        render_stats=res.stats,
        timings_s={"state": t_state, **res.timings_s},
    )
    t1 = time.perf_counter()
    scan = Scan.from_organized(res.grid, format="synth (organized)", units_reason="synthetic (mm)")
    truth.timings_s["scan"] = time.perf_counter() - t1
    return SynthScan(scan=scan, truth=truth, grid=res.grid)


@dataclass(frozen=True)
class ProtocolStep:
    """One scan of the paper's protocol."""

    fastener_id: int
    index: int
    """Scan index within the fastener (0 .. 14 R - 1)."""
    angle_deg: int
    state: int
    direction: str
    repeat: int
    """0 .. R - 1."""

    @property
    def name(self) -> str:
        """File stem, e.g. 'f003_s012_tighten_090_r2'."""
        return f"f{self.fastener_id:03d}_s{self.index:03d}_{self.direction}_{self.angle_deg:03d}_r{self.repeat}"


def protocol(n_fasteners: int, repeats: int) -> Iterator[ProtocolStep]:
    """The paper's acquisition order (section 4.2).

    Per fastener: tightening 0, 45, ..., 270 degrees, then loosening 270, 225, ..., 0, each state
    captured ``repeats`` times in a row: 7 states x 2 directions x R scans (70 at R = 5). The
    setting error is drawn once per (fastener, direction, state) and shared by its repeats.
    """
    if n_fasteners < 1 or repeats < 1:
        raise ValueError(f"need n_fasteners >= 1 and repeats >= 1, got {n_fasteners}, {repeats}")
    for f in range(n_fasteners):
        i = 0
        for direction, angles in (("tighten", ANGLES_DEG), ("loosen", ANGLES_DEG[::-1])):
            for a in angles:
                for r in range(repeats):
                    yield ProtocolStep(f, i, a, state_of(a), direction, r)
                    i += 1


def fastener_rng(seed: int, fastener_id: int) -> np.random.Generator:
    """The generator a fastener's variation is drawn from."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(fastener_id, 0)))


def setting_rng(seed: int, fastener_id: int, direction: str, angle_deg: int) -> np.random.Generator:
    """The generator of the setting (angle) error of one state."""
    return np.random.default_rng(
        np.random.SeedSequence(seed, spawn_key=(fastener_id, 1, DIRECTIONS.index(direction), int(angle_deg)))
    )


def scan_rng(seed: int, fastener_id: int, index: int) -> np.random.Generator:
    """The generator of one scan (pose jitter, noise, artefacts)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(fastener_id, 2, index)))


def true_angle(seed: int, step: ProtocolStep, cfg: FastenerConfig) -> float:
    """The physical angle of a protocol step: nominal + U(-e, e), shared by the repeats."""
    e = cfg.angle_error_deg
    if e <= 0:
        return float(step.angle_deg)
    return float(step.angle_deg + setting_rng(seed, step.fastener_id, step.direction, step.angle_deg).uniform(-e, e))


def scan_step(fastener: Fastener, step: ProtocolStep, seed: int, scanner_cfg: ScannerConfig) -> SynthScan:
    """The scan of one protocol step, deterministic from ``seed``."""
    ta = true_angle(seed, step, fastener.cfg)
    return scan_fastener(
        fastener,
        step.angle_deg,
        step.direction,
        scan_rng(seed, step.fastener_id, step.index),
        scanner_cfg,
        true_angle_deg=ta,
    )
