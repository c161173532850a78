"""Frozen configuration dataclasses: one per pipeline stage, nested in ``PipelineConfig``.

Every length is in millimetres, every angle in degrees (``_deg``). The fastener-specific
geometry (crop boxes, ROI, rod radius, thread pitch) lives in the template (``assets/templates``),
not here: a config is about *how* to process, a template about *what* is scanned.

``config_hash(cfg)`` keys labels, feature caches and models; any field change changes it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal


def _positive(name: str, value: float) -> None:
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value}")


@dataclass(frozen=True)
class PreprocessConfig:
    """Region of interest and outlier removal on the raw scan."""

    roi_margin_mm: float = 25.0
    """Margin added on every side of the template's ROI box (placed at the nominal pose), mm.
    Must cover the fastener pose uncertainty (+-20 mm)."""

    flying_pixel_threshold_mm: float = 1.5
    """Organized scans: a neighbour pixel counts as 'connected' when its depth differs by less
    than this (mm)."""

    flying_pixel_min_neighbors: int = 3
    """Organized scans: pixels with fewer connected 8-neighbours than this are removed."""

    def __post_init__(self) -> None:
        if self.roi_margin_mm < 0:
            raise ValueError(f"roi_margin_mm must be >= 0, got {self.roi_margin_mm}")
        _positive("flying_pixel_threshold_mm", self.flying_pixel_threshold_mm)
        if not 0 <= self.flying_pixel_min_neighbors <= 8:
            raise ValueError(f"flying_pixel_min_neighbors must be in 0..8, got {self.flying_pixel_min_neighbors}")


@dataclass(frozen=True)
class RegistrationConfig:
    """Place the template on the scan: a coarse search, then a fine fit, then a check."""

    method: Literal["features", "icp"] = "features"
    """'features' (default): the bolt head's flat top gives the bolt axis (x, y), the base plate's
    top plane gives height and tilt, the plate's outline gives the yaw; then the registration
    parts are checked against the scan (fitness, RMSE). Accurate where the clip, block and rail
    vary from fastener to fastener, and the bolt sinks with its angle. Needs the template's
    axis and plane parts. 'icp': a yaw grid of seeds, then point-to-point ICP of the
    registration parts (any template)."""

    coarse_yaw_range_deg: float = 15.0
    """Coarse search covers nominal yaw +- this (degrees); 3 more are added for the pose jitter."""

    coarse_yaw_step_deg: float = 1.0
    """'features': step of the yaw grid the plate outline is scored on (degrees)."""

    icp_seed_step_deg: float = 5.0
    """'icp': yaw step between the ICP seeds (degrees)."""

    coarse_translation_range_mm: float = 20.0
    """Coarse search covers the nominal position +- this in x and y (mm)."""

    scan_points: int = 300_000
    """Scan points registration looks at: a deterministic stride of the preprocessed scan."""

    scan_voxel_mm: float = 1.5
    """'icp': voxel size the scan is thinned to (mm)."""

    outline_cell_mm: float = 1.0
    """'features': cell of the grid the plate outline is traced on (mm); raised to 2.2x the
    scan's point spacing when the scan is sparser."""

    template_points: int = 3000
    """Template points used by ICP and by the fitness/RMSE check (deterministic subsample)."""

    max_correspondence_mm: float = 2.0
    """Fitness and RMSE count template points within this of a scan point (mm). 'icp': the final
    ICP stage's correspondence distance (coarser stages use 4x and 2x)."""

    max_iterations: int = 40
    """'icp': iterations per ICP stage. 'features': yaw refinements (stops earlier on convergence)."""

    min_fitness: float = 0.5
    """Below this inlier fraction of template points, registration fails."""

    max_rmse_mm: float = 1.0
    """Above this inlier RMSE (mm), registration fails."""

    max_tilt_deg: float = 10.0
    """A result tilted more than this from the nominal pose is absurd: registration fails."""

    def __post_init__(self) -> None:
        if self.method not in ("features", "icp"):
            raise ValueError(f"method must be 'features' or 'icp', got {self.method!r}")
        for name in ("coarse_yaw_step_deg", "icp_seed_step_deg", "scan_voxel_mm", "max_correspondence_mm",
                     "outline_cell_mm", "max_tilt_deg"):
            _positive(name, getattr(self, name))
        if self.coarse_yaw_range_deg < 0 or self.coarse_translation_range_mm < 0:
            raise ValueError("coarse search ranges must be >= 0")
        if self.template_points < 10:
            raise ValueError(f"template_points must be >= 10, got {self.template_points}")
        if self.scan_points < 1000:
            raise ValueError(f"scan_points must be >= 1000, got {self.scan_points}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if not 0 < self.min_fitness <= 1:
            raise ValueError(f"min_fitness must be in (0, 1], got {self.min_fitness}")
        _positive("max_rmse_mm", self.max_rmse_mm)


@dataclass(frozen=True)
class CropConfig:
    """AABB crops (boxes from the template, in the template frame) that leave the elastic rod."""

    box_margin_mm: float = 0.0
    """Grow (>0) or shrink (<0) every removal box by this on each side (mm)."""

    voxel_size_mm: float = 0.6
    """Rod points are voxel-downsampled to this (centroid per voxel), mm. 0 keeps every point.
    0.6 mm (~2.5 camera pixels at 600 mm) leaves ~28 k points on the WJ-8 clip; 0.5 mm leaves
    ~38 k, puts the centerline 0.006 mm closer to the true axis (median) and costs ~35 % more in
    normals and centerline (bench/results/pipeline.json)."""

    min_rod_points: int = 500
    """Fewer rod points than this after cropping is a failed stage."""

    def __post_init__(self) -> None:
        if self.voxel_size_mm < 0:
            raise ValueError(f"voxel_size_mm must be >= 0, got {self.voxel_size_mm}")
        if self.min_rod_points < 10:
            raise ValueError(f"min_rod_points must be >= 10, got {self.min_rod_points}")


@dataclass(frozen=True)
class NormalsConfig:
    """kNN PCA normals of the rod points."""

    k: int = 16
    """Neighbours per point (the paper's k; the point itself counts as one of them)."""

    orientation: Literal["camera", "propagate"] = "camera"
    """'camera': flip each normal to face the viewpoint (the camera is above the fastener, so
    visible rod normals face it). 'propagate': the paper's sign propagation over neighbours
    (minimum spanning tree), seeded by the camera-facing point."""

    viewpoint: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Camera centre in the scan frame (mm); scans are in the camera frame, so the origin."""

    def __post_init__(self) -> None:
        if not 3 <= self.k <= 64:
            raise ValueError(f"k must be in 3..64, got {self.k}")
        if self.orientation not in ("camera", "propagate"):
            raise ValueError(f"orientation must be 'camera' or 'propagate', got {self.orientation!r}")


@dataclass(frozen=True)
class CenterlineConfig:
    """Shift each rod point one rod radius inward along its normal; drop isolated results."""

    rod_radius_mm: float | None = None
    """Rod radius (mm); None takes the template's (6.5 mm for the WJ-8 W1 clip)."""

    refine_iterations: int = 2
    """Refinements (beyond the paper): each point's normal is replaced by the direction from the
    mean of its k neighbours' centerline points to it, and shifted again. Removes the bias of
    one-sided neighbourhoods at the rod's visible edges (0 = the paper's plain shift)."""

    outlier_voxel_mm: float = 1.0
    """Centerline points are binned in voxels of this size (mm) ..."""

    min_voxel_count: int = 3
    """... and points in a voxel (with its 26 neighbours) holding fewer than this are dropped."""

    def __post_init__(self) -> None:
        if self.rod_radius_mm is not None:
            _positive("rod_radius_mm", self.rod_radius_mm)
        _positive("outlier_voxel_mm", self.outlier_voxel_mm)
        if not 0 <= self.refine_iterations <= 10:
            raise ValueError(f"refine_iterations must be in 0..10, got {self.refine_iterations}")
        if self.min_voxel_count < 1:
            raise ValueError(f"min_voxel_count must be >= 1, got {self.min_voxel_count}")


@dataclass(frozen=True)
class PlaneConfig:
    """MSAC plane fit of the bolt's upper surface."""

    threshold_mm: float = 0.15
    """Inlier distance threshold (mm); MSAC scores inliers by their squared residual."""

    iterations: int = 300
    """Random 3-point hypotheses."""

    seed: int = 0
    """Seed of the hypothesis sampler: the fit is deterministic."""

    min_inliers: int = 30
    """Fewer inliers than this is a failed stage."""

    def __post_init__(self) -> None:
        _positive("threshold_mm", self.threshold_mm)
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.min_inliers < 3:
            raise ValueError(f"min_inliers must be >= 3, got {self.min_inliers}")


@dataclass(frozen=True)
class FeaturesConfig:
    """Distances of centerline points to the bolt-top plane, sorted, resampled to p values."""

    p: int = 4000
    """Length of the feature vector (the paper's p)."""

    def __post_init__(self) -> None:
        if not 2 <= self.p <= 100_000:
            raise ValueError(f"p must be in 2..100000, got {self.p}")


@dataclass(frozen=True)
class PipelineConfig:
    """Every stage's config. ``config_hash(cfg)`` names it in caches, labels and models."""

    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    crop: CropConfig = field(default_factory=CropConfig)
    normals: NormalsConfig = field(default_factory=NormalsConfig)
    centerline: CenterlineConfig = field(default_factory=CenterlineConfig)
    plane: PlaneConfig = field(default_factory=PlaneConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain JSON-able dict of a (nested) config dataclass."""
    return json.loads(json.dumps(asdict(cfg)))


def config_hash(cfg: Any) -> str:
    """16 hex digits of sha256 over the sorted JSON of ``cfg``."""
    blob = json.dumps(config_to_dict(cfg), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _coerce(tp: Any, value: Any) -> Any:
    """Convert a JSON/CLI value to a field's declared type (best effort, strict on numbers)."""
    tps = str(tp)
    if isinstance(value, str):
        if tps in ("int", "<class 'int'>"):
            return int(value)
        if tps in ("float", "<class 'float'>"):
            return float(value)
        if "float | None" in tps:
            return None if value.lower() in ("none", "null", "") else float(value)
        if "tuple" in tps:
            return tuple(float(v) for v in value.strip("()[] ").split(","))
    if isinstance(value, list):
        return tuple(value)
    if tps in ("float", "<class 'float'>") and isinstance(value, int):
        return float(value)
    return value


def config_from_dict(data: dict[str, Any], base: PipelineConfig | None = None) -> PipelineConfig:
    """Build a ``PipelineConfig`` from a (possibly partial) nested dict; unknown keys raise."""
    cfg = base or PipelineConfig()
    updates: dict[str, Any] = {}
    stage_fields = {f.name: f for f in fields(cfg)}
    for stage, values in data.items():
        if stage not in stage_fields:
            raise ValueError(f"unknown config section {stage!r}; known: {', '.join(stage_fields)}")
        sub = getattr(cfg, stage)
        sub_fields = {f.name: f for f in fields(sub)}
        kw = {}
        for key, value in dict(values).items():
            if key not in sub_fields:
                raise ValueError(f"unknown config field {stage}.{key}; known: {', '.join(sub_fields)}")
            kw[key] = _coerce(sub_fields[key].type, value)
        updates[stage] = replace(sub, **kw)
    return replace(cfg, **updates)


def config_with(cfg: PipelineConfig, assignments: list[str] | tuple[str, ...]) -> PipelineConfig:
    """Apply ``["normals.k=20", "features.p=7000"]``-style overrides to ``cfg``."""
    data: dict[str, dict[str, Any]] = {}
    for item in assignments:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ValueError(f"override {item!r} must look like section.field=value")
        key, value = item.split("=", 1)
        stage, name = key.strip().split(".", 1)
        data.setdefault(stage, {})[name] = value.strip()
    return config_from_dict(data, cfg)


def load_config_file(path: str) -> PipelineConfig:
    """Read a pipeline config JSON (as written beside every output)."""
    with open(path, encoding="utf-8") as fh:
        data = json.load(fh)
    return config_from_dict(data.get("pipeline", data))

