"""Frozen configuration dataclasses: one per pipeline stage, nested in ``PipelineConfig``.

Every length is in millimetres, every angle in degrees (``_deg``). The fastener-specific
geometry (crop boxes, ROI, rod radius, thread pitch) lives in the template (``assets/templates``),
not here: a config is about *how* to process, a template about *what* is scanned.

One source for every option and range (the machinery is in :mod:`cpd_viewer.config_spec`,
re-exported here):

- each field has a docstring (the string literal after it), which :func:`field_spec` reads for
  the CLI's and the GUI's help;
- a numeric field with a valid range carries it as metadata,
  ``k: int = field(default=16, metadata={"range": Range(ge=3, le=64)})``: ``__post_init__``
  checks it (:func:`check_fields`), :func:`field_spec` hands it to the CLI and the GUI and
  :func:`override` checks it per assignment; a ``Literal`` field's choices come from its type;
- :func:`override` applies ``SECTION.FIELD=VALUE`` text or a nested dict of JSON values to this
  config or any other nested config dataclass (the synthetic scanner's), converting each value by
  the field's declared type: every command, config file and workspace.json goes through it.

``config_hash(cfg)`` keys labels, feature caches and models; any field change changes it (field
metadata is not part of ``asdict``: ranges never change a hash).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from cpd_viewer.config_spec import FieldSpec as FieldSpec
from cpd_viewer.config_spec import Range as Range
from cpd_viewer.config_spec import check_fields as check_fields
from cpd_viewer.config_spec import coerce as coerce
from cpd_viewer.config_spec import config_fields as config_fields
from cpd_viewer.config_spec import field_spec as field_spec
from cpd_viewer.config_spec import override as override
from cpd_viewer.config_spec import type_name as type_name
from cpd_viewer.errors import one_line


@dataclass(frozen=True)
class PreprocessConfig:
    """Region of interest and outlier removal on the raw scan."""

    roi_margin_mm: float = field(default=25.0, metadata={"range": Range(ge=0)})
    """Margin added on every side of the template's ROI box (placed at the nominal pose), mm.
    Must cover the fastener pose uncertainty (+-20 mm)."""

    flying_pixel_threshold_mm: float = field(default=1.5, metadata={"range": Range(gt=0)})
    """Organized scans: a neighbour pixel counts as 'connected' when its depth differs by less
    than this (mm)."""

    flying_pixel_min_neighbors: int = field(default=3, metadata={"range": Range(ge=0, le=8)})
    """Organized scans: pixels with fewer connected 8-neighbours than this are removed."""

    def __post_init__(self) -> None:
        check_fields(self)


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

    coarse_yaw_range_deg: float = field(default=15.0, metadata={"range": Range(ge=0)})
    """Coarse search covers nominal yaw +- this (degrees); 3 more are added for the pose jitter."""

    coarse_yaw_step_deg: float = field(default=1.0, metadata={"range": Range(gt=0)})
    """'features': step of the yaw grid the plate outline is scored on (degrees)."""

    icp_seed_step_deg: float = field(default=5.0, metadata={"range": Range(gt=0)})
    """'icp': yaw step between the ICP seeds (degrees)."""

    coarse_translation_range_mm: float = field(default=20.0, metadata={"range": Range(ge=0)})
    """Coarse search covers the nominal position +- this in x and y (mm)."""

    scan_points: int = field(default=300_000, metadata={"range": Range(ge=1000)})
    """Scan points registration looks at: a deterministic stride of the preprocessed scan."""

    scan_voxel_mm: float = field(default=1.5, metadata={"range": Range(gt=0)})
    """'icp': voxel size the scan is thinned to (mm)."""

    outline_cell_mm: float = field(default=1.0, metadata={"range": Range(gt=0)})
    """'features': cell of the grid the plate outline is traced on (mm); raised to 2.2x the
    scan's point spacing when the scan is sparser."""

    template_points: int = field(default=3000, metadata={"range": Range(ge=10)})
    """Template points used by ICP and by the fitness/RMSE check (deterministic subsample)."""

    max_correspondence_mm: float = field(default=2.0, metadata={"range": Range(gt=0)})
    """Fitness and RMSE count template points within this of a scan point (mm). 'icp': the final
    ICP stage's correspondence distance (coarser stages use 4x and 2x)."""

    max_iterations: int = field(default=40, metadata={"range": Range(ge=1)})
    """'icp': iterations per ICP stage. 'features': yaw refinements (stops earlier on convergence)."""

    min_fitness: float = field(default=0.5, metadata={"range": Range(gt=0, le=1)})
    """Below this inlier fraction of template points, registration fails."""

    max_rmse_mm: float = field(default=1.0, metadata={"range": Range(gt=0)})
    """Above this inlier RMSE (mm), registration fails."""

    max_tilt_deg: float = field(default=10.0, metadata={"range": Range(gt=0)})
    """A result tilted more than this from the nominal pose is absurd: registration fails."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class CropConfig:
    """AABB crops (boxes from the template, in the template frame) that leave the elastic rod."""

    box_margin_mm: float = 0.0
    """Grow (>0) or shrink (<0) every removal box by this on each side (mm)."""

    voxel_size_mm: float = field(default=0.6, metadata={"range": Range(ge=0)})
    """Rod points are voxel-downsampled to this (centroid per voxel), mm. 0 keeps every point.
    0.6 mm (~2.5 camera pixels at 600 mm) leaves ~28 k points on the WJ-8 clip; 0.5 mm leaves
    ~38 k, puts the centerline 0.006 mm closer to the true axis (median) and costs ~35 % more in
    normals and centerline (bench/results/pipeline.json)."""

    min_rod_points: int = field(default=500, metadata={"range": Range(ge=10)})
    """Fewer rod points than this after cropping is a failed stage."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class NormalsConfig:
    """kNN PCA normals of the rod points."""

    k: int = field(default=16, metadata={"range": Range(ge=3, le=64)})
    """Neighbours per point (the paper's k; the point itself counts as one of them)."""

    orientation: Literal["camera", "propagate"] = "camera"
    """'camera': flip each normal to face the viewpoint (the camera is above the fastener, so
    visible rod normals face it). 'propagate': the paper's sign propagation over neighbours
    (minimum spanning tree), seeded by the camera-facing point."""

    viewpoint: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Camera centre in the scan frame (mm); scans are in the camera frame, so the origin."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class CenterlineConfig:
    """Shift each rod point one rod radius inward along its normal; drop isolated results."""

    rod_radius_mm: float | None = field(default=None, metadata={"range": Range(gt=0)})
    """Rod radius (mm); None takes the template's (6.5 mm for the WJ-8 W1 clip)."""

    refine_iterations: int = field(default=2, metadata={"range": Range(ge=0, le=10)})
    """Refinements (beyond the paper): each point's normal is replaced by the direction from the
    mean of its k neighbours' centerline points to it, and shifted again. Removes the bias of
    one-sided neighbourhoods at the rod's visible edges (0 = the paper's plain shift)."""

    outlier_voxel_mm: float = field(default=1.0, metadata={"range": Range(gt=0)})
    """Centerline points are binned in voxels of this size (mm) ..."""

    min_voxel_count: int = field(default=3, metadata={"range": Range(ge=1)})
    """... and points in a voxel (with its 26 neighbours) holding fewer than this are dropped."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class PlaneConfig:
    """MSAC plane fit of the bolt's upper surface."""

    threshold_mm: float = field(default=0.15, metadata={"range": Range(gt=0)})
    """Inlier distance threshold (mm); MSAC scores inliers by their squared residual."""

    iterations: int = field(default=300, metadata={"range": Range(ge=1)})
    """Random 3-point hypotheses."""

    seed: int = 0
    """Seed of the hypothesis sampler: the fit is deterministic."""

    min_inliers: int = field(default=30, metadata={"range": Range(ge=3)})
    """Fewer inliers than this is a failed stage."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class FeaturesConfig:
    """Distances of centerline points to the bolt-top plane, sorted, resampled to p values."""

    p: int = field(default=4000, metadata={"range": Range(ge=2, le=100_000)})
    """Length of the feature vector (the paper's p)."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class PipelineConfig:
    """Every stage's config. ``config_hash(cfg)`` names it in caches, labels and models."""

    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    """Region of interest and outlier removal."""

    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    """Template placement on the scan."""

    crop: CropConfig = field(default_factory=CropConfig)
    """Crop boxes that leave the rod."""

    normals: NormalsConfig = field(default_factory=NormalsConfig)
    """kNN PCA normals of the rod points."""

    centerline: CenterlineConfig = field(default_factory=CenterlineConfig)
    """Centerline points from the rod surface."""

    plane: PlaneConfig = field(default_factory=PlaneConfig)
    """Bolt-top plane fit."""

    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    """The CPD feature vector."""


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain JSON-able dict of a (nested) config dataclass."""
    return json.loads(json.dumps(asdict(cfg)))


def config_hash(cfg: Any) -> str:
    """16 hex digits of sha256 over the sorted JSON of ``cfg``."""
    blob = json.dumps(config_to_dict(cfg), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def config_with(cfg: PipelineConfig, assignments: list[str] | tuple[str, ...]) -> PipelineConfig:
    """Apply ``["normals.k=20", "features.p=7000"]``-style overrides to ``cfg`` (:func:`override`)."""
    return override(cfg, assignments)


def config_from_dict(
    data: Mapping[str, Any], base: PipelineConfig | None = None, *, where: str = "config"
) -> PipelineConfig:
    """A ``PipelineConfig`` from a (possibly partial) nested dict over ``base`` (:func:`override`).

    Raises:
        ValueError: An unknown section or field, or a bad value (one line, prefixed by ``where``).
    """
    return override(base or PipelineConfig(), data, option=where)


def load_config_file(path: str) -> PipelineConfig:
    """Read a pipeline config JSON: a bare config, or any JSON with a ``"pipeline"`` key (as written
    beside every output and in workspace.json).

    Raises:
        ValueError: ``<path>: <problem>`` on one line (unreadable, not JSON, unknown field, bad value).
    """
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except OSError as err:
        raise ValueError(f"{path}: cannot read ({err.strerror or one_line(err)})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({one_line(err)})") from None
    data = data.get("pipeline", data) if isinstance(data, dict) else data
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object of config sections")
    return config_from_dict(data, where=str(path))
