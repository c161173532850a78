#!/usr/bin/env python
"""How much can any scan feature generalise, given how much fasteners differ? (noise-free proxy)

For each setting of the synthetic scanner's manufacturing tolerances this builds N fasteners,
takes their TRUE deformed clip centerlines at the 14 protocol states (tighten 0..270, loosen
270..0, the +-2.25 degree setting error included; no camera, no noise, no pipeline), and
measures leave-one-fastener-out RMSE (states) of standardised ridge regressions on:

* ``cpd``      the paper's feature: sorted distances of the visible centerline to the bolt top;
* ``profile``  the centerline height along the clip (template frame, i.e. above the base plate);
* ``gap``      the true middle-arch gap;
* ``cpd+gap``, ``profile+gap`` combinations.

It is an upper bound on what the features can do when the measurement is perfect, and shows
which tolerance limits generalisation. The README's tolerance table comes from:

    .venv/bin/python scripts/tolerance_sensitivity.py --out docs/results/tolerance_sensitivity.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from cpd_viewer.core.features import resample_sorted  # noqa: E402
from cpd_viewer.evaluation.metrics import compute_metrics  # noqa: E402
from cpd_viewer.evaluation.splits import leave_one_group_out  # noqa: E402
from cpd_viewer.synth import FastenerConfig, make_fastener  # noqa: E402

ANGLES = (0, 45, 90, 135, 180, 225, 270)


def dataset(cfg: FastenerConfig, n_fasteners: int, seed: int) -> dict[str, np.ndarray]:
    y, g, cpd, prof, gap = [], [], [], [], []
    for fid in range(n_fasteners):
        f = make_fastener(np.random.default_rng([seed, fid]), cfg, fastener_id=fid)
        rng = np.random.default_rng([seed, fid, 1])
        for direction, angles in (("tighten", ANGLES), ("loosen", ANGLES[::-1])):
            for a in angles:
                st = f.state(a + rng.uniform(-cfg.angle_error_deg, cfg.angle_error_deg), direction)
                cl = st.centerline
                visible = np.hypot(cl[:, 0], cl[:, 1]) > 28.0  # not under the washer
                cpd.append(resample_sorted(st.bolt_top_z - cl[visible, 2], 256))
                prof.append(cl[::25, 2])
                gap.append([st.arch_gap_mm])
                y.append(a)
                g.append(fid)
    return {
        "y": np.array(y, float),
        "g": np.array(g),
        "cpd": np.array(cpd),
        "profile": np.array(prof),
        "gap": np.array(gap),
    }


def ridge_lofo(F: np.ndarray, y: np.ndarray, g: np.ndarray, alphas=(1e-4, 1e-3, 1e-2, 1e-1)) -> float:
    """Best-alpha leave-one-fastener-out RMSE in states (the alpha choice is the proxy's only fit)."""
    best = np.inf
    for lam in alphas:
        pred = np.zeros(len(y))
        for tr, te in leave_one_group_out(g):
            mu, sd = F[tr].mean(0), F[tr].std(0) + 1e-9
            A = (F[tr] - mu) / sd
            w = np.linalg.solve(A.T @ A + lam * len(tr) * np.eye(A.shape[1]), A.T @ (y[tr] - y[tr].mean()))
            pred[te] = ((F[te] - mu) / sd) @ w + y[tr].mean()
        best = min(best, compute_metrics(y, pred).rmse_states)
    return float(best)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fasteners", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(REPO / "docs" / "results" / "tolerance_sensitivity.json"))
    args = ap.parse_args()
    base = FastenerConfig()
    settings = [
        ("shipped defaults", {}),
        ("no free-shape perturbation", {"shape_variation_mm": 0.0}),
        ("shape 0.1 mm RMS", {"shape_variation_mm": 0.1}),
        ("shape 0.3 mm RMS (first draft)", {"shape_variation_mm": 0.3}),
        ("free height +-0.5 mm", {"free_height_tol_mm": 0.5}),
        ("arch gap at 270: 0.02-0.2 mm", {"arch_gap_at_max_range_mm": (0.02, 0.2)}),
    ]
    rows = []
    for label, change in settings:
        t0 = time.perf_counter()
        cfg = dataclasses.replace(base, **change)
        d = dataset(cfg, args.fasteners, args.seed)
        gap_rep = np.repeat(d["gap"], 16, axis=1)  # weight the scalar against the long vectors
        r = {
            "setting": label,
            "change": {k: list(v) if isinstance(v, tuple) else v for k, v in change.items()},
            "cpd": ridge_lofo(d["cpd"], d["y"], d["g"]),
            "profile": ridge_lofo(d["profile"], d["y"], d["g"]),
            "gap": ridge_lofo(d["gap"], d["y"], d["g"], alphas=(1e-6,)),
            "cpd+gap": ridge_lofo(np.c_[d["cpd"], gap_rep], d["y"], d["g"]),
            "profile+gap": ridge_lofo(np.c_[d["profile"], gap_rep], d["y"], d["g"]),
        }
        rows.append(r)
        print(
            f"{label:<34} "
            + "  ".join(f"{k} {r[k]:.3f}" for k in ("cpd", "profile", "gap", "cpd+gap", "profile+gap"))
            + f"  ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "command": " ".join(sys.argv),
                "fasteners": args.fasteners,
                "seed": args.seed,
                "base": dataclasses.asdict(base),
                "rows": rows,
            },
            indent=1,
        )
        + "\n"
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
