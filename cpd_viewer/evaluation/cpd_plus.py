"""Our methods beyond the paper, registered with the evaluation (``cpd_viewer.featuresets``).

``gap-plus``: the midpoint gap measured with the scan's own bar radius (circle fits to
cross-sections) and the centerline re-extracted with it; the same scalar regression protocol
as the paper's ``gap`` baseline, so only the measurement differs. ``cpd-plus``: CPD quantiles +
the clip's height profile + gap + bolt top + radius, standardised ridge regression with the
penalty picked by an inner fastener-grouped cross-validation (``regressors.RidgeCV``). ``profile``: the
clip's centerline height profile alone (CPD's heights, kept in place along the clip), the same
ridge.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cpd_viewer.evaluation.methods import GAP_TRAVEL_PER_MM, FeatureError, Method, register_method
from cpd_viewer.evaluation.regressors import RidgeCV as RidgeCV
from cpd_viewer.evaluation.regressors import ridge_regressor as ridge_regressor
from cpd_viewer.evaluation.regressors import scalar_regressor
from cpd_viewer.featuresets import FeatureSetError, feature_vector


def _feature(name: str):
    """The evaluation's ``feature(result, reference, template)`` for a named feature set."""

    def fn(result, reference, template) -> npt.NDArray[np.float64]:
        try:
            return feature_vector(name, result, template)
        except FeatureSetError as err:
            raise FeatureError(str(err)) from err

    fn.__name__ = fn.__qualname__ = f"{name.replace('-', '_')}_feature"
    return fn


cpd_plus_features = _feature("cpd-plus")
profile_features = _feature("profile")
gap_plus_feature = _feature("gap-plus")


register_method(
    Method(
        name="cpd-plus",
        feature=cpd_plus_features,
        regressor=ridge_regressor,
        needs="features",
        version="3",
        uses_descriptors=True,
        description="CPD quantiles + clip height profile + arch gap (measured bar radius) + bolt top; grouped-CV ridge",
    )
)


register_method(
    Method(
        name="gap-plus",
        feature=gap_plus_feature,
        regressor=scalar_regressor,
        needs="features",
        version="1",
        uses_descriptors=True,
        prior_travel_per_unit=GAP_TRAVEL_PER_MM,
        description="midpoint gap with the bar radius measured from the scan (circle fits) and the centerline "
        "re-extracted with it; the smallest binned underside over the block; same scalar regression as gap",
    )
)


register_method(
    Method(
        name="profile",
        feature=profile_features,
        regressor=ridge_regressor,
        needs="features",
        version="1",
        uses_descriptors=True,
        description="the clip's centerline height profile (64 bins along its nominal centerline, measured radius); "
        "grouped-CV ridge",
    )
)
