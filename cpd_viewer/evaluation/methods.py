"""The methods compared by ``cpd-viewer evaluate`` (the paper's Table 4), as a registry.

A method is a per-scan feature function of the pipeline result (and, optionally, of the same
fastener's fully-loose reference scan) plus a regressor factory that maps those features to a
bolt angle. Every method is evaluated on the same fastener-grouped splits, with the same
labels and the same metrics, so the comparison is fair.

Built in:

=================  ==========================================================================
``cpd``            the paper's features: centerline-to-bolt-top distances, sorted (the full
                   sorted profile is cached; ``features.p`` resamples it), the paper's net.
``icp``            raw-cloud ICP: RMSE and fitness of registering the scan's ROI cloud onto
                   the fastener's fully-loose reference scan's ROI cloud (point-to-point).
``gap``            midpoint gap: underside of the middle arch (centerline at the clip's
                   symmetry plane x = 0, minus the rod radius) above the insulation block top
                   measured from scan points (mm).
``centerline-icp`` RMSE and fitness of ICP of the scan's centerline onto the reference's.
=================  ==========================================================================

Adding a method (e.g. ``cpd-regional``) needs no change here. In your own module::

    from cpd_viewer.evaluation.methods import Method, register_method
    from cpd_viewer.evaluation.regressors import net_regressor

    def regional_features(result, reference, template):
        ...  # (d,) float vector from result.centerline, result.plane, ...; raise FeatureError
        return vec

    register_method(Method(
        name="cpd-regional", feature=regional_features, regressor=net_regressor,
        needs="features", version="1", description="region-wise centerline statistics"))

then ``cpd-viewer evaluate --plugin your.module --methods cpd,cpd-regional`` (the extraction
workers import the same plugin modules), or ``import your.module`` before calling
``cpd_viewer.evaluation.evaluate_dataset``. Bump ``version`` whenever the feature function's
output changes: it is part of the cache key (with the pipeline config and a fingerprint of
``cpd_viewer.core`` / ``pipeline``), so old features are never served for new code.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from cpd_viewer.errors import CpdError
from cpd_viewer.evaluation.regressors import net_regressor as net_regressor
from cpd_viewer.evaluation.regressors import scalar_regressor as scalar_regressor
from cpd_viewer.model.settings import PAPER_HIDDEN, SCALAR_CANDIDATES, TrainingSettings

STAGE_ORDER = ("preprocess", "registration", "crop", "normals", "centerline", "plane", "features")


class MethodError(CpdError):
    """Unknown method name, or a method registered twice."""


class FeatureError(CpdError):
    """A method cannot compute its feature on this scan (recorded as a failure, stage = method)."""


class Regressor(Protocol):
    """What a regressor factory returns: the scikit-learn estimator API on (N, d) features."""

    def fit(self, X: npt.ArrayLike, y: npt.ArrayLike, *, groups: npt.ArrayLike | None = None) -> Any:
        """Fit on (N, d) features and (N,) angles (degrees), fastener ``groups`` for inner splits."""
        ...

    def predict(self, X: npt.ArrayLike) -> Any:
        """(N,) angles (degrees)."""
        ...


def RegressionSettings(  # noqa: N802 - the former class name, kept for callers
    trainer: str = "lm",
    hidden: int = PAPER_HIDDEN,
    members: int = 1,
    scalar_candidates: tuple[str, ...] = SCALAR_CANDIDATES,
    inner_folds: int = 3,
    **more: Any,
) -> TrainingSettings:
    """The evaluation's ``TrainingSettings`` under its former name and field names.

    ``RegressionSettings(trainer=, hidden=, members=, ...)`` is
    ``TrainingSettings.evaluation(trainer=, n_hidden=, n_members=, ...)``: the paper's single
    10-unit net per fit unless told otherwise. Every method shares one instance.
    """
    return TrainingSettings.evaluation(
        trainer=trainer,
        n_hidden=hidden,
        n_members=members,
        scalar_candidates=tuple(scalar_candidates),
        inner_folds=inner_folds,
        **more,
    )


RegressorFactory = Callable[[TrainingSettings, int], Regressor]
"""``factory(settings, seed) -> unfitted regressor`` (``regressors``: net, scalar, ridge)."""


@dataclass(frozen=True)
class Method:
    """One way of turning a scan into a bolt angle.

    Attributes:
        name: Registry key and CLI name.
        feature: ``feature(result, reference, template) -> (d,)`` float vector, from a
            ``PipelineResult`` that reached ``needs``. ``reference`` is what ``reference`` built
            from the same fastener's fully-loose scan (None when the method has no reference).
            Raise ``FeatureError`` when the scan does not allow the feature (recorded, excluded).
        regressor: ``RegressorFactory``.
        needs: The last pipeline stage the feature uses: a failure at or before it fails the
            method on that scan; later stages may fail without harm.
        reference: ``reference(result, template) -> object`` built once per fastener from its
            reference scan's pipeline result; None for methods without a reference.
        derive: ``derive(cached_vector, cfg) -> regression input``; e.g. ``cpd`` caches the
            whole sorted profile and resamples it to ``cfg.features.p`` here. None: identity.
        version: Part of the cache key; bump it when ``feature``'s output changes.
        description: One line for reports.
        paper_rmse_states: The paper's Table 4 figure, when the method is one of its rows.
        truth: A *floor* method: ``feature`` and ``reference`` take the synthetic truth
            (``synth.SynthTruth``) instead of a pipeline result, so the method is a perfect
            measurement of some quantity, put through the same regression. Only synthetic
            datasets have it (others record a failure, stage 'truth').
        uses_descriptors: The feature comes from ``cpd_viewer.descriptors``: their plausibility
            warnings flag its values (``featuresets.feature_flags``).
        prior_travel_per_unit: For a scalar feature that moves with the bolt: mm of bolt travel
            per unit of the feature (the bolt top: -1; the arch gap: about -1/1.1). Gives the
            scalar regressor a physics-prior line (slope ``360 / pitch`` times this, degrees per
            unit), the one used with a single labelled fastener.
        prior_spread: That prior slope's standard deviation, as a fraction of it.
    """

    name: str
    feature: Callable[[Any, Any, Any], npt.ArrayLike]
    regressor: RegressorFactory
    needs: str = "features"
    reference: Callable[[Any, Any], Any] | None = None
    derive: Callable[[np.ndarray, Any], np.ndarray] | None = None
    version: str = "1"
    description: str = ""
    paper_rmse_states: float | None = None
    truth: bool = False
    uses_descriptors: bool = False
    prior_travel_per_unit: float | None = None
    prior_spread: float = 0.25

    def make_regressor(self, settings: TrainingSettings, seed: int, pitch_mm: float) -> Regressor:
        """An unfitted regressor for this method (its factory), with the physics prior when the
        method has one and the regressor takes it."""
        model = self.regressor(settings, seed)
        if self.prior_travel_per_unit is not None and hasattr(model, "set_prior"):
            model.set_prior(360.0 / pitch_mm * self.prior_travel_per_unit, self.prior_spread)
        return model

    def __post_init__(self) -> None:
        if self.needs not in STAGE_ORDER:
            raise ValueError(
                f"method {self.name}: needs must be a stage name ({', '.join(STAGE_ORDER)}), got {self.needs!r}"
            )

    @property
    def needs_reference(self) -> bool:
        """True for methods that compare a scan with its fastener's fully-loose reference scan."""
        return self.reference is not None

    def fails_with(self, failed_stage: str | None) -> bool:
        """Whether a pipeline failing at ``failed_stage`` leaves this method without input."""
        if self.truth:
            return False
        return failed_stage is not None and (
            failed_stage not in STAGE_ORDER or STAGE_ORDER.index(failed_stage) <= STAGE_ORDER.index(self.needs)
        )

    def inputs(self, cached: np.ndarray, cfg: Any) -> np.ndarray:
        """The regression input for one scan from its cached vector."""
        v = np.asarray(cached, dtype=np.float64)
        return np.asarray(self.derive(v, cfg), dtype=np.float64) if self.derive is not None else v


_REGISTRY: dict[str, Method] = {}
_PLUGINS: list[str] = []


def register_method(method: Method, *, replace: bool = False) -> Method:
    """Add ``method`` to the registry (``replace=True`` to redefine a name). Returns it."""
    if method.name in _REGISTRY and not replace and _REGISTRY[method.name] is not method:
        raise MethodError(f"method {method.name!r} is already registered")
    _REGISTRY[method.name] = method
    return method


def get_method(name: str) -> Method:
    """The registered method called ``name``.

    Raises:
        MethodError: Unknown name (the message lists the known ones).
    """
    try:
        return _REGISTRY[name]
    except KeyError:
        raise MethodError(f"unknown method {name!r}; known: {', '.join(_REGISTRY)}") from None


def available_methods() -> list[str]:
    """Registered method names, built-ins first."""
    return list(_REGISTRY)


def load_plugins(modules: list[str] | tuple[str, ...]) -> list[str]:
    """Import plugin modules that register methods; remembered so extraction workers import them too.

    Raises:
        MethodError: A module cannot be imported.
    """
    for m in modules:
        try:
            importlib.import_module(m)
        except ImportError as err:
            raise MethodError(f"--plugin {m}: cannot import ({err})") from err
        if m not in _PLUGINS:
            _PLUGINS.append(m)
    return list(_PLUGINS)


def plugin_modules() -> list[str]:
    """Modules ``load_plugins`` imported (the workers repeat them)."""
    return list(_PLUGINS)


# -- shared geometry ------------------------------------------------------------------------------


def _to_template(result: Any, points: np.ndarray) -> np.ndarray:
    """Scan-frame points into the registered template frame (``T_scan_template^-1``)."""
    from cpd_viewer.types import transform_points

    T = np.asarray(result.registration.T_scan_template, dtype=np.float64)
    return transform_points(np.asarray(np.linalg.inv(T), dtype=np.float64), points)


ROI_SOURCE_VOXEL_MM = 3.0
"""``icp``: the scan's ROI cloud is thinned to this voxel size (mm) ..."""
ROI_TARGET_VOXEL_MM = 0.5
"""... and the reference's to this one: a dense target keeps the sampling difference between two
scans out of the point-to-point RMSE (it measures the distance to the reference *surface*)."""
ICP_SCHEDULE: tuple[tuple[float, int], ...] = ((6.0, 15), (3.0, 15), (1.5, 20))
"""(max correspondence mm, iterations) per ICP level; RMSE/fitness are the last level's."""
CENTERLINE_VOXEL_MM = 0.5
"""``centerline-icp``: both centerlines are thinned to this voxel size (mm)."""


def roi_cloud(result: Any, template: Any, voxel_mm: float) -> np.ndarray:
    """(M, 3) template-frame scan points inside the template's ROI box, voxel-thinned (0: all)."""
    from cpd_viewer.core.geometry import voxel_downsample

    p = _to_template(result, result.preprocess.points)
    p = p[template.roi.contains(p)]
    if len(p) < 100:
        raise FeatureError(f"only {len(p)} scan points inside the ROI")
    return voxel_downsample(p, voxel_mm)[0] if voxel_mm > 0 else p


def template_centerline(result: Any, voxel_mm: float = CENTERLINE_VOXEL_MM) -> np.ndarray:
    """(C, 3) the extracted centerline in the registered template frame, voxel-thinned."""
    from cpd_viewer.core.geometry import voxel_downsample

    c = _to_template(result, result.centerline.points)
    if len(c) < 20:
        raise FeatureError(f"only {len(c)} centerline points")
    return voxel_downsample(c, voxel_mm)[0] if voxel_mm > 0 else c


@dataclass(frozen=True)
class IcpTarget:
    """A reference cloud with its k-d tree, built once per fastener."""

    points: np.ndarray
    tree: Any


def icp_target(points: np.ndarray) -> IcpTarget:
    """Wrap reference points with a ``cKDTree``."""
    from scipy.spatial import cKDTree

    return IcpTarget(points, cKDTree(points))


def icp_rmse_fitness(
    source: np.ndarray, target: IcpTarget, schedule: tuple[tuple[float, int], ...] = ICP_SCHEDULE
) -> np.ndarray:
    """[RMSE mm, fitness] of point-to-point ICP of ``source`` onto ``target`` from the identity.

    Both are in their own registered template frame, so only deformation (and noise) remains.
    """
    from cpd_viewer.core.registration import icp_point_to_point

    T = np.eye(4)
    res = None
    for dist, iters in schedule:
        res = icp_point_to_point(
            source, target.tree, T, max_correspondence=dist, max_iterations=iters, target_points=target.points
        )
        T = res.T_target_source
    if res is None or not np.isfinite(res.rmse):
        raise FeatureError("ICP found no correspondences")
    return np.array([res.rmse, res.fitness])


# -- built-in feature functions -------------------------------------------------------------------


def cpd_profile(result: Any, reference: Any, template: Any) -> np.ndarray:
    """The whole sorted distance profile (C,) of the centerline to the bolt-top plane (mm)."""
    return np.sort(np.asarray(result.features.distances, dtype=np.float64))


def cpd_resample(profile: np.ndarray, cfg: Any) -> np.ndarray:
    """The paper's p features from a cached profile: exactly ``core.features.resample_sorted``."""
    from cpd_viewer.core.features import resample_sorted

    return resample_sorted(profile, int(cfg.features.p))


def icp_reference(result: Any, template: Any) -> IcpTarget:
    """The reference scan's ROI cloud (template frame, ``ROI_TARGET_VOXEL_MM``) and its tree."""
    return icp_target(roi_cloud(result, template, ROI_TARGET_VOXEL_MM))


def icp_feature(result: Any, reference: IcpTarget, template: Any) -> np.ndarray:
    """[RMSE mm, fitness] of point-to-point ICP of the scan's ROI cloud onto the reference's."""
    return icp_rmse_fitness(roi_cloud(result, template, ROI_SOURCE_VOXEL_MM), reference)


def centerline_reference(result: Any, template: Any) -> IcpTarget:
    """The reference scan's centerline (template frame, thinned) and its tree."""
    return icp_target(template_centerline(result))


def centerline_icp_feature(result: Any, reference: IcpTarget, template: Any) -> np.ndarray:
    """[RMSE mm, fitness] of point-to-point ICP of the scan's centerline onto the reference's."""
    return icp_rmse_fitness(template_centerline(result), reference)


GAP_TRAVEL_PER_MM = -1.0 / 1.1
"""Bolt travel per mm of arch gap: the arch moves lambda x the travel, lambda about 1.0-1.3."""

GAP_MIN_SLAB_POINTS = 10
GAP_MIN_BLOCK_POINTS = 20


def midpoint_gap(result: Any, template: Any) -> dict[str, float]:
    """The midpoint-gap measurement and its parts (template frame, mm).

    The centerline points within ``slab_half_width_mm`` of the clip's symmetry plane x = 0 (and
    over the block in y) are the middle arch at its apex; their median height minus the rod
    radius is the arch underside (a noise-robust lowest point: the arch is level across the
    slab). The block top is the median height of the scan points in ``block_top_box``.

    Returns:
        ``{"gap_mm", "arch_underside_mm", "block_top_mm", "n_slab", "n_block"}``.

    Raises:
        FeatureError: Too few centerline points in the slab or scan points on the block top.
    """
    spec = template.midpoint_gap or {}
    try:
        half = float(spec["slab_half_width_mm"])
        lo = np.asarray(spec["block_top_box"]["min"], dtype=np.float64)
        hi = np.asarray(spec["block_top_box"]["max"], dtype=np.float64)
    except (KeyError, TypeError) as err:
        raise FeatureError(f"template {template.name} has no midpoint_gap spec ({err})") from err
    c = _to_template(result, result.centerline.points)
    slab = c[(np.abs(c[:, 0]) <= half) & (c[:, 1] >= lo[1]) & (c[:, 1] <= hi[1])]
    if len(slab) < GAP_MIN_SLAB_POINTS:
        raise FeatureError(f"only {len(slab)} centerline points within {half} mm of the symmetry plane")
    p = _to_template(result, result.preprocess.points)
    block = p[np.all((p >= lo) & (p <= hi), axis=1)]
    if len(block) < GAP_MIN_BLOCK_POINTS:
        raise FeatureError(f"only {len(block)} scan points on the insulation block top")
    underside = float(np.median(slab[:, 2])) - float(result.centerline.rod_radius_mm)
    top = float(np.median(block[:, 2]))
    return {
        "gap_mm": underside - top,
        "arch_underside_mm": underside,
        "block_top_mm": top,
        "n_slab": float(len(slab)),
        "n_block": float(len(block)),
    }


def gap_feature(result: Any, reference: Any, template: Any) -> np.ndarray:
    """[gap mm]: the middle arch's underside above the insulation block top (``midpoint_gap``)."""
    return np.array([midpoint_gap(result, template)["gap_mm"]])


def _builtins() -> None:
    register_method(
        Method(
            name="cpd",
            feature=cpd_profile,
            derive=cpd_resample,
            regressor=net_regressor,
            needs="features",
            version="1",
            paper_rmse_states=0.2196,
            description="CPD: sorted centerline-to-bolt-top distances (p), the paper's net",
        )
    )
    register_method(
        Method(
            name="icp",
            feature=icp_feature,
            reference=icp_reference,
            regressor=scalar_regressor,
            needs="registration",
            version="1",
            paper_rmse_states=1.4355,
            description="raw-cloud ICP vs the fastener's fully-loose scan: [RMSE, fitness]",
        )
    )
    register_method(
        Method(
            name="gap",
            feature=gap_feature,
            regressor=scalar_regressor,
            needs="centerline",
            version="1",
            paper_rmse_states=0.8673,
            prior_travel_per_unit=GAP_TRAVEL_PER_MM,
            description="midpoint gap: middle-arch underside above the insulation block (mm)",
        )
    )
    register_method(
        Method(
            name="centerline-icp",
            feature=centerline_icp_feature,
            reference=centerline_reference,
            regressor=scalar_regressor,
            needs="centerline",
            version="1",
            paper_rmse_states=0.9271,
            description="centerline ICP vs the fastener's fully-loose centerline: [RMSE, fitness]",
        )
    )


_builtins()

DEFAULT_METHODS = ("cpd", "icp", "gap", "centerline-icp")

__all__ = [
    "DEFAULT_METHODS",
    "FeatureError",
    "Method",
    "MethodError",
    "RegressionSettings",
    "Regressor",
    "available_methods",
    "get_method",
    "load_plugins",
    "midpoint_gap",
    "net_regressor",
    "plugin_modules",
    "register_method",
    "scalar_regressor",
]
