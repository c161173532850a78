"""Benchmark: train the angle regressor on 3,150 scans x p=4000 features, each trainer; predict latency.

Workload (issue 3 section 7): 50 synthetic fasteners x 7 states x 9 repeated scans = 3,150 samples
of p = 4000 sorted-distance-like features, n = 10 hidden units. Targets (issue): LM <= 30 s,
L-BFGS / Adam <= 30 s on the 2-core machine, one scan's prediction < 1 ms.

The features imitate the CPD profile (sorted centerline-to-bolt-plane distances, mm): a monotone
quantile curve whose level and shape change smoothly with the bolt angle, plus per-fastener
offset / gain / shape (the variation that limits generalisation) and per-scan noise, sorted.
Deterministic from the seed. Accuracy is also reported on 5 further fasteners never trained on.

    .venv/bin/python bench/bench_train.py [--repeats 3] [--out bench/results/train.json]

Writes ``bench/results/train.json``: command, git commit, machine, versions, sizes, per-trainer
fit times (median / min over repeats), epochs, held-out RMSE, predict latency, peak RSS.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from cpd_viewer import __version__  # noqa: E402
from cpd_viewer.model import AngleRegressor, EnsembleRegressor  # noqa: E402

ANGLES_DEG = np.arange(7) * 45.0  # states 1..7


def make_dataset(
    n_fasteners: int, n_repeats: int, p: int, seed: int, first_fastener: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Synthetic CPD-like features.

    Returns:
        X (N, p) float64 sorted distances (mm), y (N,) angles (deg), groups (N,) fastener ids;
        N = n_fasteners * 7 * n_repeats.
    """
    rng = np.random.default_rng([seed, first_fastener])
    t = np.linspace(0.0, 1.0, p)
    X, y, g = [], [], []
    for f in range(n_fasteners):
        offset = rng.normal(0.0, 0.25)  # mm: clip seated higher / lower
        gain = 1.0 + rng.normal(0.0, 0.05)  # rod arch height
        shape = rng.normal(0.0, 0.08)  # arch profile
        sens = 1.0 + rng.normal(0.0, 0.08)  # how much this clip deflects per degree
        for a in ANGLES_DEG:
            u = a / 270.0
            for _ in range(n_repeats):
                # quantile curve of distances: the rod presses down (level falls) and the arch
                # flattens (exponent grows) as the bolt tightens
                base = gain * (1.5 + 7.0 * t ** (1.4 + shape + 0.5 * sens * u))
                level = offset - 0.9 * sens * u + rng.normal(0.0, 0.03)
                bump = 0.25 * sens * u * np.sin(np.pi * t) ** 2
                d = base + level + bump + rng.normal(0.0, 0.04, p)
                X.append(np.sort(d))
                y.append(a)
                g.append(first_fastener + f)
    return np.asarray(X), np.asarray(y), np.asarray(g)


def machine() -> dict[str, object]:
    """The machine (``cpd_viewer.provenance``) and torch's thread count."""
    import torch

    from cpd_viewer.provenance import machine_info

    return {**machine_info(), "torch_threads": torch.get_num_threads()}


def git_commit() -> tuple[str | None, bool | None]:
    """HEAD, and whether the model package or this bench differ from it."""
    from cpd_viewer.provenance import git_info

    info = git_info(REPO, paths=("cpd_viewer/model", "bench/bench_train.py"))
    return (info["commit"] if info["dirty"] is not None else None), info["dirty"]


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def time_predict(fn, x: np.ndarray, repeats: int = 2000) -> dict[str, float]:
    for _ in range(50):
        fn(x)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return {
        "median_ms": statistics.median(times) * 1e3,
        "min_ms": min(times) * 1e3,
        "p99_ms": float(np.percentile(times, 99)) * 1e3,
    }


def min_time(fn, repeats: int = 7) -> float:
    """Minimum wall time of ``fn()`` over ``repeats`` calls: filters out time lost to other processes."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def lm_cost_model(model: AngleRegressor, X: np.ndarray, threads: int) -> dict[str, float]:
    """Fastest time of one LM epoch at the fit's sizes, and the fit time it adds up to.

    On a shared machine a fit's wall time includes whatever other processes took; the minimum
    over repeats of a short, faithful replay of one epoch (J J^T, gradient norm, then per damping
    trial the step and the new residuals) does not, so the sum estimates the fit on idle cores.
    """
    from cpd_viewer.model import lm
    from cpd_viewer.model.net import Params

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        Xt = torch.from_numpy((X[model.train_index_] - model.mean_) / model.std_)
        w = {k: torch.from_numpy(np.asarray(v)) for k, v in model.weights_.items()}
        params = Params(w["W1"], w["b1"], w["W2"], w["b2"].reshape(()))
        trials = float(np.mean([h["trials"] for h in model.history_]))
        mu = float(np.median([h["mu"] for h in model.history_]))
        yt = torch.from_numpy((model.y_mean_ - model.y_mean_) + np.zeros(len(Xt)))
        K1 = lm.input_gram(Xt)
        lin = lm.linearise(params, Xt)
        r = lin.out - yt
        buffer = torch.empty(len(Xt), len(Xt), dtype=torch.float64)

        def epoch() -> None:
            system = lm.SampleSpaceSystem(lin, Xt, K1, r, params, method=model.lm_solver, buffer=buffer)
            system.grad_norm()
            for k in range(max(1, round(trials))):
                delta = system.step(mu * 10**k)
                lm.linearise(Params.from_flat(params.flat() + delta, params.n_hidden, params.n_features), Xt)

        out = {
            "threads": threads,
            "solver": model.lm_solver,
            "n_fit_part": len(Xt),
            "trials_per_epoch": trials,
            "input_gram_s": min_time(lambda: lm.input_gram(Xt), 3),
            "epoch_s": min_time(epoch, 5),
        }
    finally:
        torch.set_num_threads(previous)
    out["fit_s_estimate"] = out["input_gram_s"] + model.n_iter_ * out["epoch_s"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="fits per trainer (median reported)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--p", type=int, default=4000)
    ap.add_argument("--n-hidden", type=int, default=10)
    ap.add_argument("--trainers", default="lm,lbfgs,adam")
    ap.add_argument("--ensemble", action="store_true", help="also time a 5-member LM ensemble")
    ap.add_argument(
        "--no-torch-threads-variant",
        dest="torch_threads_variant",
        action="store_false",
        help="skip the runs with num_threads=None (torch's --threads for training)",
    )
    ap.add_argument("--repeats-torch-threads", type=int, default=1, help="fits per trainer in that variant")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "train.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    machine_before = machine()
    commit, dirty = git_commit()
    t0 = time.perf_counter()
    X, y, groups = make_dataset(50, 9, args.p, seed=0)
    Xte, yte, _ = make_dataset(5, 9, args.p, seed=0, first_fastener=1000)
    t_data = time.perf_counter() - t0
    const_rmse = rmse(np.full_like(yte, y.mean()), yte)

    def run_trainer(trainer: str, num_threads: int | None, repeats: int) -> tuple[dict[str, object], AngleRegressor]:
        times, cpu, runs = [], [], []
        for _ in range(repeats):
            model = AngleRegressor(n_hidden=args.n_hidden, trainer=trainer, seed=0, num_threads=num_threads)
            c0, t0 = time.process_time(), time.perf_counter()
            model.fit(X, y, groups=groups)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            runs.append(model)
        model = runs[0]
        pred = model.predict(Xte)
        out = {
            "fit_s_median": statistics.median(times),
            "fit_s_min": min(times),
            "fit_s_all": times,
            "cpu_s_all": cpu,  # process CPU time: with one thread, what the fit costs on an idle core
            "loadavg_1min_after": os.getloadavg()[0],
            "epochs": model.n_iter_,
            "best_epoch": model.best_iter_,
            "stop_reason": model.stop_reason_,
            "s_per_epoch_min": min(times) / max(1, model.n_iter_),
            "lm_trials_per_epoch": (
                float(np.mean([h["trials"] for h in model.history_])) if trainer == "lm" and model.history_ else None
            ),
            "val_rmse_deg": model.metrics_["val_rmse_deg"],
            "train_rmse_deg": model.metrics_["train_rmse_deg"],
            "heldout_rmse_deg": rmse(pred, yte),
            "heldout_rmse_state": rmse(pred, yte) / 45.0,
            "identical_repeats": all(np.array_equal(m.predict(Xte), pred) for m in runs[1:]),
            "threads": num_threads or torch.get_num_threads(),
        }
        return out, model

    # Library defaults (num_threads=1: training pinned to one thread), then as the issue specifies
    # the bench, torch.set_num_threads(args.threads) for training too (num_threads=None). On a
    # shared machine the second is where other processes hurt: Adam and L-BFGS run many small
    # operations, LM many memory-bound ones, each waiting for a descheduled thread. Results of
    # the two differ in the last bits (BLAS reductions depend on the thread count).
    results: dict[str, object] = {}
    torch_threads: dict[str, object] = {}
    fitted: dict[str, AngleRegressor] = {}
    for trainer in args.trainers.split(","):
        results[trainer], fitted[trainer] = run_trainer(trainer, 1, args.repeats)
        print(f"{trainer}: {results[trainer]}", flush=True)
        if args.torch_threads_variant:
            torch_threads[trainer], _ = run_trainer(trainer, None, args.repeats_torch_threads)
            print(f"{trainer} ({args.threads} torch threads): {torch_threads[trainer]}", flush=True)

    lm_idle: list[dict[str, float]] = []
    if "lm" in fitted:
        lm_idle = [lm_cost_model(fitted["lm"], X, thr) for thr in sorted({args.threads, 1})]
        print(f"lm cost model: {lm_idle}", flush=True)

    ensemble_result = None
    if args.ensemble:
        t = time.perf_counter()
        ens = EnsembleRegressor(AngleRegressor(n_hidden=args.n_hidden, trainer="lm"), n_members=5).fit(
            X, y, groups=groups
        )
        t_ens = time.perf_counter() - t
        mean, std = ens.predict_with_uncertainty(Xte)
        ensemble_result = {
            "n_members": 5,
            "fit_s": t_ens,
            "heldout_rmse_deg": rmse(mean, yte),
            "mean_std_deg": float(std.mean()),
            "predict_one_scan": time_predict(ens.predict_with_uncertainty, Xte[0]),
        }
        print(f"ensemble: {ensemble_result}", flush=True)

    model = next(iter(fitted.values()))
    x1 = Xte[0]
    latency = {
        "numpy_one_scan": time_predict(model.predict, x1),
        "torch_one_scan": time_predict(lambda x: model.predict(x, backend="torch"), x1),
    }
    t = time.perf_counter()
    for _ in range(10):
        model.predict(Xte)
    latency["numpy_batch_per_scan_us"] = (time.perf_counter() - t) / 10 / len(Xte) * 1e6
    print(f"predict: {latency}", flush=True)

    out = {
        "benchmark": "train",
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "git_commit": commit,
        "git_dirty": dirty,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine_before,
        "loadavg_after": list(os.getloadavg()),
        "note": "the machine is shared: a load average above ~1 means other work competed for the 2 cores",
        "versions": {
            "cpd_viewer": __version__,
            "python": platform.python_version(),
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
        "sizes": {
            "n_train": int(len(X)),
            "n_fasteners": 50,
            "p": int(X.shape[1]),
            "n_hidden": args.n_hidden,
            "n_params": int(args.n_hidden * X.shape[1] + 2 * args.n_hidden + 1),
            "n_heldout": int(len(Xte)),
            "heldout_fasteners": 5,
        },
        "repeats": args.repeats,
        "data_gen_s": t_data,
        "constant_predictor_heldout_rmse_deg": const_rmse,
        "trainers": results,
        "trainers_torch_threads": torch_threads,
        "lm_idle_estimate": lm_idle,
        "ensemble": ensemble_result,
        "predict": latency,
        "targets": {"lm_fit_s": 30, "lbfgs_fit_s": 30, "adam_fit_s": 30, "predict_one_scan_ms": 1},
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    from cpd_viewer.atomic import write_json

    write_json(args.out, out, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
