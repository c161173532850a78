"""Pipeline latency on a fixed full-resolution synthetic scan, and an Open3D-defaults baseline.

    .venv/bin/python bench/bench_pipeline.py [--repeats 7] [--scale 1.0] [--seed 0] [--angle 135]

Measures, in one process and one run (so the machine's load is shared by both):
- ours: every stage and end to end (median and min of ``--repeats`` runs after a warm-up run),
  the re-run from normals onward after a k change (16 -> 20, the neighbour cache is reused) and
  after a p change (4000 -> 7000), with ``run_pipeline(previous=...)``;
- numba: loading the compiled kernels from the on-disk cache, and (``--compile``) compiling them
  from scratch in a subprocess with an empty cache: both excluded from the stage timings;
- the baseline: the same stages written the way an Open3D user would, in the paper's order
  (voxel-downsample the whole scan, statistical outlier removal, point-to-point ICP from the
  nominal pose, crops with Open3D bounding boxes, ``estimate_normals`` +
  ``orient_normals_consistent_tangent_plane``, shift, statistical outlier removal,
  ``segment_plane``, distances), and the ratio baseline / ours.

Other engineers share the machine: the load average is recorded before and after, and each run
is appended to the ``history`` of bench/results/pipeline.json (re-run when ``uptime`` is low and
compare). Writes bench/results/pipeline.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _common import RESULTS, git_commit, machine, peak_rss_mib, versions, write_result  # noqa: E402

STAGES = ("preprocess", "registration", "crop", "normals", "centerline", "plane", "features")


def make_scan(scale: float, seed: int, angle: int):
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener

    fa = make_fastener(np.random.default_rng(seed), fastener_id=seed)
    return scan_fastener(fa, angle, "tighten", np.random.default_rng(1000 + seed), ScannerConfig(scale=scale))


def _stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, dtype=float)
    return {
        "median_ms": round(float(np.median(a)), 3),
        "min_ms": round(float(a.min()), 3),
        "max_ms": round(float(a.max()), 3),
    }


# --- the Open3D-defaults baseline ------------------------------------------------------------


def open3d_baseline(points: np.ndarray, template, k: int = 16, p: int = 4000) -> tuple[np.ndarray, dict[str, float]]:
    """The CPD stages with Open3D defaults in the paper's order. Returns (features, stage ms)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    t: dict[str, float] = {}

    def tic() -> float:
        return time.perf_counter()

    t0 = tic()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))  # float64: the fast path
    down = pc.voxel_down_sample(0.5)
    clean, _ = down.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    t["preprocess"] = (tic() - t0) * 1e3

    t0 = tic()
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(template.registration_points))
    res = reg.registration_icp(
        src, clean, 2.0, template.nominal_T_scan_template, reg.TransformationEstimationPointToPoint()
    )
    T = np.asarray(res.transformation)
    t["registration"] = (tic() - t0) * 1e3

    t0 = tic()

    def obb(box) -> o3d.geometry.OrientedBoundingBox:
        centre = 0.5 * (box.min + box.max)
        return o3d.geometry.OrientedBoundingBox(T[:3, :3] @ centre + T[:3, 3], T[:3, :3], box.max - box.min)

    roi = clean.crop(obb(template.roi))
    rod = roi
    for b in template.crop_boxes:
        inside = obb(b).get_point_indices_within_bounding_box(rod.points)
        rod = rod.select_by_index(inside, invert=True)
    top = clean.crop(obb(template.bolt_top_box))
    t["crop"] = (tic() - t0) * 1e3

    t0 = tic()
    rod.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    rod.orient_normals_consistent_tangent_plane(k)
    nrm = np.asarray(rod.normals)
    pts = np.asarray(rod.points)
    if np.mean(np.einsum("ij,ij->i", nrm, -pts)) < 0:  # propagation picks a global sign: face the camera
        nrm = -nrm
    t["normals"] = (tic() - t0) * 1e3

    t0 = tic()
    cl = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts - template.rod_radius_mm * nrm))
    cl, _ = cl.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    t["centerline"] = (tic() - t0) * 1e3

    t0 = tic()
    (a, b, c, d), _ = top.segment_plane(distance_threshold=0.15, ransac_n=3, num_iterations=300)
    t["plane"] = (tic() - t0) * 1e3

    t0 = tic()
    n = np.array([a, b, c])
    dist = np.sort(np.abs(np.asarray(cl.points) @ n + d) / np.linalg.norm(n))
    feats = np.interp(np.linspace(0, len(dist) - 1, p), np.arange(len(dist)), dist)
    t["features"] = (tic() - t0) * 1e3
    t["total"] = sum(t.values())
    return feats, t


# --- numba ---------------------------------------------------------------------------------------


def numba_compile_from_scratch() -> float:
    """Seconds to compile every kernel in a fresh process with an empty cache."""
    with tempfile.TemporaryDirectory() as d:
        code = (
            "import time; t = time.perf_counter(); from cpd_viewer.core import kernels; kernels.warm_up(); "
            "print(time.perf_counter() - t)"
        )
        env = {**os.environ, "NUMBA_CACHE_DIR": d}
        out = subprocess.run(
            [sys.executable, "-c", code],
            env=env,
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).resolve().parent.parent,
        )
        return float(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--baseline-repeats", type=int, default=5)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--angle", type=int, default=135)
    ap.add_argument(
        "--compile",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also time a from-scratch numba compile in a subprocess (~20 s)",
    )
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    if args.repeats < 5:
        ap.error("--repeats must be >= 5")

    load_start = [round(x, 2) for x in os.getloadavg()]
    t0 = time.perf_counter()
    from cpd_viewer.core import kernels

    kernels.warm_up()
    numba_load_s = time.perf_counter() - t0 - 0.0
    from cpd_viewer.config import PipelineConfig
    from cpd_viewer.pipeline import run_pipeline
    from cpd_viewer.template import load_template

    tpl = load_template()
    s = make_scan(args.scale, args.seed, args.angle)
    scan = s.scan
    cfg = PipelineConfig()

    # Warm-up (first call paths, template model cache), then the timed runs.
    base = run_pipeline(scan, tpl, cfg)
    if not base.ok:
        print(f"pipeline failed on the bench scan: {base.failed_stage}: {base.error}", file=sys.stderr)
        return 1
    stage_ms: dict[str, list[float]] = {k: [] for k in STAGES}
    e2e, e2e_cpu = [], []
    for _ in range(args.repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        r = run_pipeline(scan, tpl, cfg)
        e2e.append((time.perf_counter() - w0) * 1e3)
        e2e_cpu.append((time.process_time() - c0) * 1e3)
        for k in STAGES:
            stage_ms[k].append(r.timings_ms[k])

    cfg_k = replace(cfg, normals=replace(cfg.normals, k=20))
    cfg_p = replace(cfg, features=replace(cfg.features, p=7000))
    rerun: dict[str, dict] = {}
    for name, c in (("k_16_to_20", cfg_k), ("p_4000_to_7000", cfg_p)):
        run_pipeline(scan, tpl, c, previous=base)  # warm
        ts, reused = [], ()
        for _ in range(args.repeats):
            w0 = time.perf_counter()
            rr = run_pipeline(scan, tpl, c, previous=base)
            ts.append((time.perf_counter() - w0) * 1e3)
            reused = rr.reused
        rerun[name] = {**_stats(ts), "reused_stages": list(reused)}
    # Reuse correctness: a re-run gives the same features as a fresh run with that config.
    fresh_k = run_pipeline(scan, tpl, cfg_k)
    same = bool(np.array_equal(run_pipeline(scan, tpl, cfg_k, previous=base).feature_vector, fresh_k.feature_vector))

    # The baseline, same process, same scan.
    pts = np.ascontiguousarray(scan.points, dtype=np.float64)
    open3d_baseline(pts, tpl)  # warm
    b_stage: dict[str, list[float]] = {k: [] for k in (*STAGES, "total")}
    b_e2e = []
    for _ in range(args.baseline_repeats):
        w0 = time.perf_counter()
        _, bt = open3d_baseline(pts, tpl)
        b_e2e.append((time.perf_counter() - w0) * 1e3)
        for k, v in bt.items():
            b_stage[k].append(v)

    compile_s = numba_compile_from_scratch() if args.compile else None
    load_end = [round(x, 2) for x in os.getloadavg()]

    ours_med = float(np.median(e2e))
    base_med = float(np.median(b_e2e))
    result = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "commit": git_commit(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine(),
        "loadavg_start": load_start,
        "loadavg_end": load_end,
        "versions": versions("numpy", "scipy", "open3d", "numba"),
        "input": {
            "synth_seed": args.seed,
            "angle_deg": args.angle,
            "scale": args.scale,
            "scan_points": int(scan.n_points),
            "organized_shape": list(scan.organized_shape or ()),
            "roi_points": int(base.preprocess.n_roi),
            "registration_scan_points": int(base.registration.n_scan_points),
            "rod_points": int(len(base.crop.rod_points)),
            "centerline_points": int(len(base.centerline.points)),
            "bolt_top_points": int(len(base.crop.bolt_top_points)),
            "k": cfg.normals.k,
            "p": cfg.features.p,
        },
        "repeats": args.repeats,
        "baseline_repeats": args.baseline_repeats,
        "ours": {
            "stages": {k: _stats(v) for k, v in stage_ms.items()},
            "end_to_end": _stats(e2e),
            "end_to_end_cpu": _stats(e2e_cpu),
        },
        "rerun": {**rerun, "features_identical_to_fresh_run": same},
        "baseline_open3d": {"stages": {k: _stats(v) for k, v in b_stage.items()}, "end_to_end": _stats(b_e2e)},
        "ratio_baseline_over_ours": round(base_med / ours_med, 2),
        "numba": {
            "load_from_cache_s": round(numba_load_s, 3),
            "compile_from_scratch_s": None if compile_s is None else round(compile_s, 2),
        },
        "registration": {
            "fitness": base.registration.fitness,
            "rmse_mm": base.registration.rmse,
            "iterations": base.registration.iterations,
        },
        "peak_rss_mib": round(peak_rss_mib(), 1),
        "targets_ms": {"end_to_end": 150, "end_to_end_aim": 100, "rerun": 20, "ratio_min": 8},
    }
    _print_table(result)
    if not args.no_write:
        out = RESULTS / "pipeline.json"
        history = []
        if out.exists():
            try:
                old = json.loads(out.read_text())
                history = old.get("history", [])
            except (OSError, json.JSONDecodeError):
                history = []
        history.append(
            {k: result[k] for k in ("time_utc", "commit", "loadavg_start", "loadavg_end")}
            | {
                "ours_e2e_median_ms": result["ours"]["end_to_end"]["median_ms"],
                "rerun_k_median_ms": rerun["k_16_to_20"]["median_ms"],
                "rerun_p_median_ms": rerun["p_4000_to_7000"]["median_ms"],
                "baseline_e2e_median_ms": result["baseline_open3d"]["end_to_end"]["median_ms"],
                "ratio": result["ratio_baseline_over_ours"],
            }
        )
        result["history"] = history[-20:]
        print(f"wrote {write_result('pipeline', result)}")
    return 0


def _print_table(r: dict) -> None:
    o, b = r["ours"]["stages"], r["baseline_open3d"]["stages"]
    print(
        f"{r['input']['scan_points']} points ({r['input']['scale']}x), k={r['input']['k']}, p={r['input']['p']}; "
        f"load {r['loadavg_start']} -> {r['loadavg_end']}; {r['machine']['cores']} cores"
    )
    print(f"{'stage':<14}{'ours median':>12}{'ours min':>10}{'open3d median':>15}")
    for k in STAGES:
        print(f"{k:<14}{o[k]['median_ms']:>12.1f}{o[k]['min_ms']:>10.1f}{b[k]['median_ms']:>15.1f}")
    e, be = r["ours"]["end_to_end"], r["baseline_open3d"]["end_to_end"]
    print(f"{'end to end':<14}{e['median_ms']:>12.1f}{e['min_ms']:>10.1f}{be['median_ms']:>15.1f}")
    for name, v in r["rerun"].items():
        if isinstance(v, dict):
            print(f"re-run {name:<18}{v['median_ms']:>8.1f} ms (min {v['min_ms']:.1f})")
    print(
        f"ratio open3d / ours: {r['ratio_baseline_over_ours']}x; numba cache load {r['numba']['load_from_cache_s']} s, "
        f"compile from scratch {r['numba']['compile_from_scratch_s']} s; peak RSS {r['peak_rss_mib']} MiB"
    )


if __name__ == "__main__":
    raise SystemExit(main())
