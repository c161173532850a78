"""The batch's per-estimate flags (``line.models.BatchModels.flags``): the training sets' ambiguous /
novel checks and the models' own bound (an unbounded model flags every one of its estimates)."""

from __future__ import annotations

import numpy as np

from cpd_viewer.evaluation.ambiguity import NeighbourIndex
from cpd_viewer.line.models import BatchModels


def test_flags_carry_the_models_bound_on_the_estimates_it_makes():
    rng = np.random.default_rng(0)
    X_train = rng.normal(size=(200, 3))
    y_train = rng.choice([0.0, 45.0, 90.0], size=200)
    bm = BatchModels(1, "gap-plus", absolute=(1, object()))
    X = np.vstack([X_train[:2], [[50.0, 50.0, 50.0]]])
    assert bm.flags(X, ["a", "b", "c"]) == [(), (), ()]
    bm.indexes["absolute"] = NeighbourIndex(X_train, y_train)
    flags = bm.flags(X, ["a", "b", "c"])
    assert any(f.startswith("novel") for f in flags[2]) and not any(f.startswith("novel") for f in flags[0])
    bm.model_flags["absolute"] = ("unbounded model: ...",)
    flags = bm.flags(X, ["a", "b", "c"])
    assert all("unbounded model: ..." in f for f in flags)
    # a relative partner: its bound only on the rows that have a reference (a relative estimate)
    bm.relative = (2, object(), "rel-gap")
    bm.refs = {"b": (None, np.zeros(3))}  # type: ignore[dict-item]
    bm.model_flags["relative"] = ("unbounded model: rel",)
    flags = bm.flags(X, ["a", "b", "c"])
    assert "relative unbounded model: rel" in flags[1]
    assert not any("relative" in f for f in flags[0] + flags[2])
