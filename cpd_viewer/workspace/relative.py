"""The reference-relative feature sets in a workspace (``featuresets.RELATIVE_BASE``: rel-top, rel-gap).

The cache holds each scan's *absolute* vector of the base set (the bolt top's height, the arch
gap). A relative input is the scan's vector minus its fastener's reference scan's
(``LabelStore.set_reference``), and the model learns the angle *change* since the reference:

    x_rel = x(scan) - x(reference)        y_rel = angle(scan) - angle(reference)
    estimate = angle(reference) + model(x_rel)

A scan whose fastener has no reference (or whose reference has no features) gets no relative
estimate: it is excluded from training with the reason, and its suggestion says what to do.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cpd_viewer.store import FeatureCache, LabelStore, Reference, TrainingArrays


def reference_vectors(store: LabelStore, cache: FeatureCache, key: str) -> dict[str, tuple[Reference, np.ndarray]]:
    """Fastener id -> (its reference, the reference scan's cached base vector); fasteners whose
    reference has no cached vector are left out."""
    refs = store.references()
    out: dict[str, tuple[Reference, np.ndarray]] = {}
    for f, ref in refs.items():
        s = store.get_scan(ref.scan_id)
        if s is None:
            continue
        e = cache.get(s.sha256, key)
        if e is not None and e.ok:
            out[f] = (ref, np.asarray(e.features, np.float64))
    return out


def relative_arrays(ta: TrainingArrays, store: LabelStore, cache: FeatureCache, key: str) -> TrainingArrays:
    """``ta`` (absolute base vectors, labels) made relative to each fastener's reference; scans
    without a usable reference move to ``excluded`` with the reason. The reference scans stay in:
    their relative input is zero and their target is zero (the model learns where zero is)."""
    refs = reference_vectors(store, cache, key)
    all_refs = store.references()
    keep, X, y = [], [], []
    excluded = dict(ta.excluded)
    for i, g in enumerate(ta.groups):
        hit = refs.get(str(g))
        if hit is None:
            why = (
                "its reference scan has no features yet"
                if str(g) in all_refs
                else f"fastener {g} has no reference scan (mark one)"
            )
            excluded[int(ta.scan_ids[i])] = why
            continue
        ref, xr = hit
        keep.append(i)
        X.append(np.asarray(ta.X[i], np.float64) - xr)
        y.append(float(ta.y[i]) - ref.angle_deg)
    idx = np.asarray(keep, np.int64)
    return replace(
        ta,
        X=np.asarray(X, np.float64).reshape(len(keep), ta.X.shape[1] if ta.X.ndim == 2 else 0),
        y=np.asarray(y, np.float64),
        groups=ta.groups[idx],
        directions=ta.directions[idx],
        scan_ids=ta.scan_ids[idx],
        excluded=dict(sorted(excluded.items())),
    )


def relative_input(
    store: LabelStore, cache: FeatureCache, key: str, fastener_id: str | None, x: np.ndarray
) -> tuple[np.ndarray, Reference] | str:
    """(x - the reference's vector, the reference) for one scan, or why there is none."""
    if not fastener_id:
        return "the scan has no fastener id, so no reference"
    ref = store.get_reference(fastener_id)
    if ref is None:
        return f"fastener {fastener_id} has no reference scan: mark one (its state must be known)"
    hit = reference_vectors(store, cache, key).get(fastener_id)
    if hit is None:
        return f"the reference scan #{ref.scan_id} of fastener {fastener_id} has no features yet"
    return np.asarray(x, np.float64) - hit[1], ref


def predict_all_relative(store: LabelStore, cache: FeatureCache, model, version: int, key: str) -> int:
    """Store relative estimates (reference angle + predicted change) for every scan with cached
    base features whose fastener has a usable reference; returns how many."""
    scans = store.list_scans("all")
    m = cache.load_matrix([r.scan.sha256 for r in scans], key)
    if not len(m.sha256) or m.X.shape[1] != model.n_features_in_:
        return 0
    refs = reference_vectors(store, cache, key)
    row_of = {r.scan.sha256: r.scan for r in scans}
    rows, Xr, base = [], [], []
    for sha, x in zip(m.sha256, m.X, strict=True):
        s = row_of[sha]
        hit = refs.get(str(s.fastener_id)) if s.fastener_id else None
        if hit is None:
            continue
        rows.append(s.id)
        Xr.append(np.asarray(x, np.float64) - hit[1])
        base.append(hit[0].angle_deg)
    if not rows:
        return 0
    mean, std = model.predict_with_uncertainty(np.asarray(Xr, np.float64))
    return store.put_predictions(
        version, [(i, float(b + a), float(sd)) for i, b, a, sd in zip(rows, base, mean, std, strict=True)]
    )


__all__ = ["predict_all_relative", "reference_vectors", "relative_arrays", "relative_input"]
