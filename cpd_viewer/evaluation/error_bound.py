"""How far off can a model be on a fastener it has not seen? A bound from its own validation.

A regressor whose training includes a fastener-grouped cross-validation has out-of-fold errors
for every training scan: each is the error on a fastener that fold did not see. The worst error
per fastener, over the training fasteners, is a sample of "the worst a new fastener gets". The
next fastener can be worse than all of them; the Robson-Whitlock estimate of the upper end of a
distribution from its two largest order statistics, ``2 m(F) - m(F-1)``, says by how much
(Robson & Whitlock 1964, Biometrika 51: 33-39). When that bound exceeds the big-error limit
(2 states), no single prediction of the model can be trusted within it, however typical its
input looks: each is flagged.

This is the check a folded signal with a fastener-dependent fold needs (the paper's raw-cloud
ICP baseline on the wide worlds: a 135 degree scan of one fastener gives the features of a
250 degree scan of others, and every per-scan check is blind to it), and it is silent on a
model whose worst validated fastener was far from the limit.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

BIG_ERROR_STATES = 2.0
"""A prediction this many states off its label is a large error (``evaluate``'s ``big_errors``);
a model whose bound exceeds it is *unbounded*."""


def worst_error_bound_deg(abs_errors_deg: npt.ArrayLike, groups: npt.ArrayLike) -> float | None:
    """The Robson-Whitlock upper bound of the per-fastener worst absolute error (degrees).

    Args:
        abs_errors_deg: (N,) out-of-fold absolute errors of the training scans.
        groups: (N,) their fastener ids.

    Returns:
        ``2 m(F) - m(F-1)`` of the per-fastener maxima ``m`` sorted ascending; None with fewer
        than two fasteners or no finite error.
    """
    e = np.asarray(abs_errors_deg, np.float64).reshape(-1)
    g = np.asarray(groups).reshape(-1)
    if len(e) != len(g):
        raise ValueError(f"{len(e)} errors but {len(g)} groups")
    ok = np.isfinite(e)
    e, g = e[ok], g[ok]
    if len(e) == 0:
        return None
    per = np.sort([float(e[g == f].max()) for f in np.unique(g)])
    if len(per) < 2:
        return None
    return float(2.0 * per[-1] - per[-2])


def model_error_bound_deg(model: Any) -> float | None:
    """The bound of a fitted regressor that kept its inner CV (``cv_abs_errors_deg_`` and
    ``cv_groups_``), or None."""
    e = getattr(model, "cv_abs_errors_deg_", None)
    g = getattr(model, "cv_groups_", None)
    if e is None or g is None:
        return None
    b = worst_error_bound_deg(e, g)
    return None if b is None or not math.isfinite(b) else b


def bound_message(bound_deg: float) -> str:
    """The flag as a reader sees it."""
    return (
        f"unbounded model: in its cross-validation a fastener it had not seen could be off by up to "
        f"{bound_deg / 45.0:.1f} states (Robson-Whitlock bound of the worst fasteners)"
    )


__all__ = ["BIG_ERROR_STATES", "bound_message", "model_error_bound_deg", "worst_error_bound_deg"]
