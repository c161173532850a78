"""Named regression inputs computed from a finished ``PipelineResult``: one place for the
evaluation methods and the workspace's model to agree on what a feature vector means.

=============  =================================================================================
``cpd``        the paper's: sorted centerline-to-bolt-top distances resampled to ``features.p``
               (the template's nominal bar radius, as the paper).
``gap-plus``   ours: the middle arch's gap to the insulation block (mm), with the bar radius
               measured from the scan and the centerline re-extracted with it
               (``cpd_viewer.descriptors``). One number, anchored to the paper's definition of
               270 degrees ("the arch just touches the block").
``cpd-plus``   CPD quantiles (measured radius) + the clip's height profile + gap + bolt top +
               radius: the combination we explored (see the README's accuracy section).
``profile``    the clip's centerline height profile alone (64 bins along its nominal centerline,
               template frame, measured radius): CPD's heights without sorting away where
               along the clip they are (region-wise centerline statistics).
=============  =================================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

N_QUANTILES = 64
N_BINS = 64


def compute_descriptors(result: Any, template: Any, **kwargs: Any) -> Any:
    """``cpd_viewer.descriptors.compute_descriptors``, imported on first use: the names and
    descriptions below stay cheap to import (the workspace reads them)."""
    from cpd_viewer.descriptors import compute_descriptors as compute

    return compute(result, template, **kwargs)


@dataclass(frozen=True)
class FeatureSetInfo:
    """What a feature set is, beside the function that computes it."""

    name: str
    description: str
    """One line for people (the app's Model tab, ``cpd-viewer init --features``)."""
    hidden_units: int
    """Hidden units of the workspace's net on this set when ``TrainingSettings.n_hidden`` is None."""
    workspace: bool = True
    """Offered as a workspace model's feature set (``WORKSPACE_FEATURE_SETS``)."""


FEATURE_SET_INFOS: dict[str, FeatureSetInfo] = {}
"""Feature-set name -> its ``FeatureSetInfo`` (each set is described right after its function)."""


def _describe(info: FeatureSetInfo) -> FeatureSetInfo:
    FEATURE_SET_INFOS[info.name] = info
    return info


class FeatureSetError(ValueError):
    """The scan does not allow this feature set (e.g. the arch gap is not measurable)."""


def fill_along(profile: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Empty bins (NaN: under the washer, cropped) take the linear interpolation of their
    neighbours along the clip, so every scan yields a finite vector of the same meaning."""
    ok = np.isfinite(profile)
    if not ok.any():
        raise FeatureSetError("no centerline point matched the template's nominal clip centerline")
    idx = np.arange(len(profile))
    return np.interp(idx, idx[ok], profile[ok])


def _checked(result):
    if not result.ok:
        raise FeatureSetError(f"{result.failed_stage} failed: {result.error}")
    return result


def _descriptors(result, template):
    """The scan's descriptors; ``FeatureSetError`` with the reason when a plausibility check of
    them failed (a failed value is never a model input)."""
    d = compute_descriptors(_checked(result), template, n_bins=N_BINS)
    if d.diagnostics.status == "fail":
        raise FeatureSetError("implausible: " + "; ".join(m for m in d.diagnostics.messages))
    return d


# Hidden units measured by fastener-grouped CV on the demo workspace (5 fasteners x 14 states,
# scale 0.5, 3 seeds; ``cpd-viewer demo``): gap-plus n = 1/2/3/5 gave 0.124/0.127/0.123/0.123
# states over all 5 fasteners, 0.164/0.153/0.152/0.159 over the 3 labelled ones, so the 1-D input
# gets a 3-unit net; cpd-plus (131 inputs, ~40 labels) n = 3/10 gave 1.29/1.25 states (worst seed
# 1.45/1.54): the smaller net, within the seed spread and a third of the weights. 'cpd' keeps the
# paper's n = 10.


def cpd_vector(result, template) -> npt.NDArray[np.float64]:
    return np.asarray(_checked(result).feature_vector, dtype=np.float64)


_describe(
    FeatureSetInfo(
        "cpd", "the paper's sorted centerline-to-bolt-top distances (p values), the reference", hidden_units=10
    )
)


def gap_plus_vector(result, template) -> npt.NDArray[np.float64]:
    d = _descriptors(result, template)
    if not np.isfinite(d.gap.gap_mm):
        raise FeatureSetError(
            f"arch gap not measurable ({d.gap.n_arch_points} arch, {d.gap.n_block_points} block points)"
        )
    return np.array([d.gap.gap_mm])


_describe(
    FeatureSetInfo(
        "gap-plus",
        "the middle arch's gap to the insulation block (mm), bar radius measured from the scan",
        hidden_units=3,
    )
)


def cpd_plus_vector(result, template) -> npt.NDArray[np.float64]:
    d = _descriptors(result, template)
    if not np.isfinite(d.gap.gap_mm):
        raise FeatureSetError(
            f"arch gap not measurable ({d.gap.n_arch_points} arch, {d.gap.n_block_points} block points)"
        )
    radius = d.radius.radius_mm if np.isfinite(d.radius.radius_mm) else template.rod_radius_mm
    return np.r_[d.cpd_quantiles, fill_along(d.profile), d.gap.gap_mm, d.bolt_top_z_mm, radius]


_describe(
    FeatureSetInfo("cpd-plus", "CPD quantiles + clip height profile + arch gap + bolt top + bar radius", hidden_units=3)
)


def profile_vector(result, template) -> npt.NDArray[np.float64]:
    d = _descriptors(result, template)
    return fill_along(d.profile)


_describe(
    FeatureSetInfo(
        "profile",
        "the clip's centerline height profile (64 bins along its nominal centerline)",
        hidden_units=10,
        workspace=False,
    )
)


def top_vector(result, template) -> npt.NDArray[np.float64]:
    from cpd_viewer.pipeline import bolt_top_height

    r = _checked(result)
    top = bolt_top_height(r.registration.T_scan_template, r.plane)
    if not np.isfinite(top):
        raise FeatureSetError("the bolt top's height is not measurable")
    return np.array([top])


_describe(FeatureSetInfo("top", "the bolt top's height above the base plate (mm)", hidden_units=3, workspace=False))

RELATIVE_BASE: dict[str, str] = {"rel-top": "top", "rel-gap": "gap-plus"}
"""Reference-relative feature set -> the absolute set it subtracts (the fastener's reference
scan's value from the scan's). The cache holds the absolute vectors; the workspace subtracts."""

_describe(
    FeatureSetInfo(
        "rel-top",
        "the bolt top's height change since the fastener's reference scan (mm): "
        "the bolt travel; needs a reference scan per fastener",
        hidden_units=3,
    )
)
_describe(
    FeatureSetInfo(
        "rel-gap",
        "the arch gap's change since the fastener's reference scan (mm); needs a reference scan per fastener",
        hidden_units=3,
    )
)


def base_feature_set(name: str) -> str:
    """The set whose per-scan vectors are cached for ``name`` (itself unless reference-relative)."""
    return RELATIVE_BASE.get(name, name)


def is_relative(name: str) -> bool:
    """True for the reference-relative feature sets (``RELATIVE_BASE``)."""
    return name in RELATIVE_BASE


FEATURE_SETS: dict[str, Callable[[object, object], npt.NDArray[np.float64]]] = {
    "cpd": cpd_vector,
    "gap-plus": gap_plus_vector,
    "cpd-plus": cpd_plus_vector,
    "profile": profile_vector,
    "top": top_vector,
}
"""Feature-set name -> ``fn(pipeline_result, template) -> (d,) finite float vector``."""

WORKSPACE_FEATURE_SETS: tuple[str, ...] = ("gap-plus", "rel-top", "rel-gap", "cpd", "cpd-plus")
"""The feature sets a workspace model can use, in the order the app lists them (the default first)."""


def describe(name: str) -> str:
    """The feature set's one-line description; ``FeatureSetError`` for an unknown name."""
    try:
        return FEATURE_SET_INFOS[name].description
    except KeyError:
        raise FeatureSetError(f"unknown feature set {name!r}; known: {', '.join(FEATURE_SETS)}") from None


def hidden_units(name: str) -> int:
    """Default hidden units of the workspace's net on this feature set (10, the paper's, when unknown)."""
    info = FEATURE_SET_INFOS.get(name)
    return 10 if info is None else info.hidden_units


USES_DESCRIPTORS: frozenset[str] = frozenset({"gap-plus", "cpd-plus", "profile", "rel-gap"})
"""Feature sets computed from ``cpd_viewer.descriptors`` (their plausibility checks apply)."""


def feature_flags(name: str, result, template) -> tuple[str, ...]:
    """The warnings a feature set's value carries for one scan: the pipeline's checks stage and,
    for descriptor-based sets, the descriptors' checks. Shown with every prediction made from it.
    Empty for a clean scan; a failed check raises in ``feature_vector`` instead."""
    flags: list[str] = []
    checks = getattr(result, "checks", None)
    if checks is not None and checks.diagnostics.status == "warn":
        flags += [f"checks: {m}" for m in checks.diagnostics.messages]
    if name in USES_DESCRIPTORS and result.ok:
        d = compute_descriptors(result, template, n_bins=N_BINS)
        if d.diagnostics.status == "warn":
            flags += [f"descriptors: {m}" for m in d.diagnostics.messages]
    return tuple(flags)


def feature_vector(name: str, result, template) -> npt.NDArray[np.float64]:
    """The named feature set's vector for one scan; ``FeatureSetError`` when it cannot be computed.
    A reference-relative set gives its absolute base vector (the workspace subtracts the
    reference's)."""
    name = base_feature_set(name)
    try:
        fn = FEATURE_SETS[name]
    except KeyError:
        raise FeatureSetError(f"unknown feature set {name!r}; known: {', '.join(FEATURE_SETS)}") from None
    v = fn(result, template)
    if not np.all(np.isfinite(v)):
        raise FeatureSetError(f"{name}: the feature vector has NaN/inf")
    return v
