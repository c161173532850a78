"""Is the paper's CPD limited by its features or by its net?

Fits a standardised ridge regression (penalty by grouped inner CV; ``cpd_plus.RidgeCV``) to the
cached CPD vectors of the full evaluation (``cpd-viewer evaluate --synth 50x5 --scale 0.5 ...
--cache DIR``, README "Accuracy"), on the same fastener-grouped holdout splits (5 test
fasteners x 10 repetitions, seed 0), at several p. Needs that cache (it computes what is missing,
which takes the evaluation's time).

    .venv/bin/python scripts/cpd_ridge_check.py --cache /work/evalruns/cache-final \\
        --out docs/results/synth50x5/cpd_ridge.json
"""

from __future__ import annotations

import argparse

import numpy as np

from cpd_viewer.config import PipelineConfig
from cpd_viewer.core.features import resample_sorted
from cpd_viewer.evaluation.cpd_plus import RidgeCV
from cpd_viewer.evaluation.datasets import SynthDataset
from cpd_viewer.evaluation.extract import FeatureSpec, extract_features
from cpd_viewer.evaluation.run import write_json
from cpd_viewer.evaluation.splits import grouped_holdout_splits
from cpd_viewer.store.features import FeatureCache


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, help="the evaluation's feature cache directory")
    ap.add_argument("--p", default="64,256,4000", help="feature lengths (default 64,256,4000)")
    ap.add_argument("--out", help="write the RMSEs as JSON")
    args = ap.parse_args()
    ds = SynthDataset(50, 5, seed=0, scale=0.5)
    spec = FeatureSpec("cpd", PipelineConfig())
    table, _ = extract_features(ds, [spec], FeatureCache(args.cache), workers=2, progress=True)
    X, idx = table.inputs(spec)
    y = np.array([ds.items[i].angle_deg for i in idx], float)
    g = np.array([ds.items[i].fastener for i in idx])
    splits = grouped_holdout_splits(g, n_test_groups=5, repetitions=10, seed=0)
    out: dict[str, dict[str, float]] = {}
    for p in (int(v) for v in args.p.split(",")):
        Xp = X if p == X.shape[1] else np.stack([resample_sorted(np.sort(r), p) for r in X])
        rmse = []
        for tr, te in splits:
            m = RidgeCV(inner_folds=4, seed=0).fit(Xp[tr], y[tr], groups=g[tr])
            rmse.append(float(np.sqrt(np.mean((m.predict(Xp[te]) - y[te]) ** 2))) / 45.0)
        out[str(p)] = {"rmse_states_mean": float(np.mean(rmse)), "rmse_states_std": float(np.std(rmse))}
        print(f"p={p:5d}  ridge RMSE {np.mean(rmse):.3f} +- {np.std(rmse):.3f} states", flush=True)
    if args.out:
        write_json(args.out, {"command": "scripts/cpd_ridge_check.py", "n_scans": int(len(y)), "ridge_on_cpd": out})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
