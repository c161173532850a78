"""The "next most useful scan" queue: which unlabelled scan to show the annotator next."""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from cpd_viewer.store import ANGLES_DEG, ScanFilter

if TYPE_CHECKING:
    from cpd_viewer.store import FeatureCache, LabelStore, ModelRecord


def next_useful(
    store: LabelStore,
    cache: FeatureCache,
    *,
    config_hash: str,
    model: ModelRecord | None,
    exclude: Iterable[int] = (),
    min_per_state: int = 2,
    types: tuple[tuple[str, ...], str] | None = None,
) -> int | None:
    """The unlabelled scan whose label would help the model most.

    With several fastener types (``types``: the types and the default one, for scans that
    record none), the type with the fewest labels that still has unlabelled scans is served
    first, and everything below is counted within that type.

    With a model (``model``: the active, usable one): until every state holds ``min_per_state``
    labels, the scan predicted nearest to the least-covered state (cold start covering every
    state); then the most uncertain (largest ensemble spread). Without a model: the unlabelled
    scan whose feature summary (median projection distance of its CPD vector under
    ``config_hash``, which falls monotonically with the bolt angle) is farthest from every
    labelled one: a spread over the whole range of states. Scans without features come last,
    round-robin over fasteners.

    Returns:
        A scan id, or None when no unlabelled scan is left (outside ``exclude``).
    """
    skip = set(exclude)
    rows = [r for r in store.list_scans(ScanFilter.preset("queue")) if r.scan.id not in skip]
    if not rows:
        return None
    all_rows = store.list_scans("all")
    counts = store.counts().per_state
    if types is not None:
        names, default = types

        def type_of(r) -> str:
            return r.scan.fastener_type if r.scan.fastener_type in names else default

        labelled = {t: 0 for t in names}
        for r in all_rows:
            if r.label is not None:
                labelled[type_of(r)] += 1
        waiting = {type_of(r) for r in rows}
        serve = min(waiting, key=lambda t: (labelled[t], names.index(t)))
        rows = [r for r in rows if type_of(r) == serve]
        all_rows = [r for r in all_rows if type_of(r) == serve]
        counts = {a: 0 for a in ANGLES_DEG}
        for r in all_rows:
            if r.label is not None:
                counts[r.label.angle_deg] = counts.get(r.label.angle_deg, 0) + 1
    if model is not None:
        preds = [(r.scan.id, r.prediction) for r in rows if r.prediction is not None]
        if preds:
            lacking = [a for a in ANGLES_DEG if counts[a] < min_per_state]
            if lacking:
                target = min(lacking, key=lambda a: (counts[a], a))
                best_id, best = min(preds, key=lambda ip: (abs(ip[1].angle_deg - target), ip[0]))
                if abs(best.angle_deg - target) <= 45:
                    return best_id
            return max(preds, key=lambda ip: (ip[1].std_deg or 0.0, -ip[0]))[0]
    # Cold start: spread over the feature summary.
    entries = cache.get_many([r.scan.sha256 for r in all_rows], config_hash)

    def summary(sha: str) -> float | None:
        e = entries.get(sha)
        return None if e is None or not e.ok or e.features is None else float(np.median(e.features))

    have = [v for v in (summary(r.scan.sha256) for r in all_rows if r.label is not None) if v is not None]
    with_f = []
    for r in rows:
        v = summary(r.scan.sha256)
        if v is not None:
            with_f.append((r, v))
    if with_f:
        if not have:
            vals = np.array([v for _, v in with_f])
            mid = float(np.median(vals))  # start mid-range, then the farthest-point rule spreads out
            return min(with_f, key=lambda rv: (abs(rv[1] - mid), rv[0].scan.id))[0].scan.id
        return max(with_f, key=lambda rv: (min(abs(rv[1] - h_) for h_ in have), -rv[0].scan.id))[0].scan.id
    # No features at all: alternate fasteners, in import order.
    labelled_per_fastener: dict[str | None, int] = {}
    for r in all_rows:
        if r.label is not None:
            labelled_per_fastener[r.scan.fastener_id] = labelled_per_fastener.get(r.scan.fastener_id, 0) + 1
    return min(rows, key=lambda r: (labelled_per_fastener.get(r.scan.fastener_id, 0), r.scan.id)).scan.id


__all__ = ["next_useful"]
