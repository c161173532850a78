"""Write a synthetic data set: the paper's protocol over N fasteners, scans + manifest + config.

Layout of ``out_dir``::

    f000_s000_tighten_000_r0.ply ...   one scan per protocol step (camera frame, mm)
    f000_s000_tighten_000_r0_truth.npz (with ``truth=True``: labels, outliers, centerline, pose)
    manifest.csv                        one row per scan, protocol order (written last)
    synth_config.json                   effective configs, seed, version, per-fastener variation

Each scan depends only on (seed, fastener, scan index), so the files are identical whatever the
number of worker processes. Every file is written atomically (temporary name, then rename); the
manifest comes last, so a killed run leaves complete scans and no manifest.
"""

from __future__ import annotations

import csv
import io as _io
import json
import multiprocessing as mp
import os
import re
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from cpd_viewer import __version__
from cpd_viewer.atomic import write_text
from cpd_viewer.errors import CpdError
from cpd_viewer.synth.config import FastenerConfig, ScannerConfig
from cpd_viewer.synth.scanner import ProtocolStep, SynthScan, fastener_rng, make_fastener, protocol, scan_step

FORMATS: tuple[str, ...] = ("ply", "pcd", "npy")
"""Scan file formats: binary PLY of the valid points (float32), or the organized (H, W, 3)
float32 grid with NaN holes as PCD or NPY."""

SYNTH_FORMAT = "cpd_viewer.synth/1"
"""Version tag of ``synth_config.json`` and the manifest's columns."""

MANIFEST_COLUMNS: tuple[str, ...] = (
    "scan",
    "fastener_id",
    "index",
    "angle_deg",
    "state",
    "direction",
    "repeat",
    "true_angle_deg",
    "bolt_travel_mm",
    "arch_gap_mm",
    "rod_radius_mm",
    "noise_sigma_mm",
    "n_points",
    "jitter_dx_mm",
    "jitter_dy_mm",
    "jitter_dz_mm",
    "jitter_yaw_deg",
    "jitter_pitch_deg",
    "jitter_roll_deg",
    *(f"T{i}{j}" for i in range(4) for j in range(4)),
    "bolt_top_nx",
    "bolt_top_ny",
    "bolt_top_nz",
    "bolt_top_d",
)
"""manifest.csv columns: T_ij is T_scan_template (the true pose); the bolt-top plane is
``n . p + d = 0`` in the scan frame; jitter is the pose off nominal in the template frame."""

_OURS = re.compile(
    r"^(f\d{3,}_s\d{3,}_(tighten|loosen)_\d{3}_r\d+(_truth\.npz|\.(ply|pcd|npy))|manifest\.csv|synth_config\.json)$"
)


def _row(step: ProtocolStep, fname: str, s: SynthScan) -> dict[str, Any]:
    t = s.truth
    j = t.pose_jitter
    row: dict[str, Any] = {
        "scan": fname,
        "fastener_id": step.fastener_id,
        "index": step.index,
        "angle_deg": step.angle_deg,
        "state": step.state,
        "direction": step.direction,
        "repeat": step.repeat,
        "true_angle_deg": f"{t.true_angle_deg:.6f}",
        "bolt_travel_mm": f"{t.bolt_travel_mm:.6f}",
        "arch_gap_mm": f"{t.arch_gap_mm:.6f}",
        "rod_radius_mm": f"{t.rod_radius_mm:.6f}",
        "noise_sigma_mm": f"{t.noise_sigma_mm:.6f}",
        "n_points": s.scan.n_points,
        "jitter_dx_mm": f"{j.get('dx_mm', 0.0):.6f}",
        "jitter_dy_mm": f"{j.get('dy_mm', 0.0):.6f}",
        "jitter_dz_mm": f"{j.get('dz_mm', 0.0):.6f}",
        "jitter_yaw_deg": f"{j.get('yaw_deg', 0.0):.6f}",
        "jitter_pitch_deg": f"{j.get('pitch_deg', 0.0):.6f}",
        "jitter_roll_deg": f"{j.get('roll_deg', 0.0):.6f}",
        "bolt_top_nx": f"{t.bolt_top_normal[0]:.9f}",
        "bolt_top_ny": f"{t.bolt_top_normal[1]:.9f}",
        "bolt_top_nz": f"{t.bolt_top_normal[2]:.9f}",
        "bolt_top_d": f"{t.bolt_top_offset:.6f}",
    }
    for i in range(4):
        for k in range(4):
            row[f"T{i}{k}"] = f"{t.T_scan_template[i, k]:.9f}"
    return row


# --- worker side ---------------------------------------------------------------------------------

_W: dict[str, Any] = {}


def _init_worker(
    seed: int, fcfg: FastenerConfig, scfg: ScannerConfig, out: str, fmt: str, truth: bool, threads: int
) -> None:
    from cpd_viewer.synth import camera

    camera.RAYCAST_THREADS = threads
    _W.clear()
    _W.update(seed=seed, fcfg=fcfg, scfg=scfg, out=Path(out), fmt=fmt, truth=truth, fasteners={})


def _work(step: ProtocolStep) -> dict[str, Any]:
    from cpd_viewer.io import write_npy, write_npz, write_pcd, write_ply

    fasteners = _W["fasteners"]
    fa = fasteners.get(step.fastener_id)
    if fa is None:
        fasteners.clear()  # the protocol visits fasteners in order: keep one
        fa = make_fastener(fastener_rng(_W["seed"], step.fastener_id), _W["fcfg"], fastener_id=step.fastener_id)
        fasteners[step.fastener_id] = fa
    s = scan_step(fa, step, _W["seed"], _W["scfg"])
    fname = f"{step.name}.{_W['fmt']}"
    path = _W["out"] / fname
    if _W["fmt"] == "ply":
        write_ply(path, s.scan.points.astype(np.float32))
    elif _W["fmt"] == "pcd":
        write_pcd(path, s.grid.astype(np.float32))
    else:
        write_npy(path, s.grid.astype(np.float32))
    if _W["truth"]:
        t = s.truth
        write_npz(
            _W["out"] / f"{step.name}_truth.npz",
            labels=t.labels,
            outliers=t.outliers,
            normals=t.normals,
            true_points=t.true_points,
            centerline_scan=t.centerline_scan,
            T_scan_template=t.T_scan_template,
            rod_radius_mm=np.float64(t.rod_radius_mm),
            arch_gap_mm=np.float64(t.arch_gap_mm),
            bolt_travel_mm=np.float64(t.bolt_travel_mm),
            bolt_top_plane=np.append(t.bolt_top_normal, t.bolt_top_offset),
        )
    return _row(step, fname, s)


# --- driver --------------------------------------------------------------------------------------


def _prepare_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise CpdError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise CpdError(f"{out}: directory is not empty (use --force to replace its synthetic scans)")
        for p in out.iterdir():  # only what a previous run wrote; the manifest first
            if p.name == "manifest.csv":
                p.unlink()
        for p in out.iterdir():
            if p.is_file() and _OURS.match(p.name):
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _atomic_text(path: Path, text: str) -> None:
    write_text(path, text)


def generate(
    out_dir: str | os.PathLike[str],
    *,
    n_fasteners: int,
    repeats: int,
    seed: int,
    scanner_cfg: ScannerConfig | None = None,
    fastener_cfg: FastenerConfig | None = None,
    fmt: str = "ply",
    workers: int = 2,
    force: bool = False,
    truth: bool = False,
    progress: bool = True,
    on_scan: Callable[[dict[str, Any]], None] | None = None,
) -> Path:
    """Generate ``n_fasteners x 14 x repeats`` scans into ``out_dir``; returns the manifest path.

    Args:
        out_dir: Output directory (created; must be empty unless ``force``).
        n_fasteners, repeats: Protocol size (70 scans per fastener at 5 repeats).
        seed: Everything is derived from it (``np.random.SeedSequence(seed, spawn_key=...)``).
        scanner_cfg, fastener_cfg: Effective configs (defaults when None).
        fmt: 'ply' (valid points, float32), 'pcd' or 'npy' (organized grid with NaN holes).
        workers: Processes (1 runs in this process). Results do not depend on it.
        force: Replace the synthetic files of a previous run in a non-empty ``out_dir``.
        truth: Also write ``<scan>_truth.npz`` (per-pixel labels, outliers, normals, centerline).
        progress: A tqdm bar on stderr.
        on_scan: Called with each manifest row as it completes (protocol order).

    Raises:
        CpdError: ``out_dir`` is not empty (without ``force``) or not a directory.
        ValueError: Bad sizes or format.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    if n_fasteners < 1 or repeats < 1:
        raise ValueError(f"need --fasteners >= 1 and --repeats >= 1, got {n_fasteners}, {repeats}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    scfg = scanner_cfg or ScannerConfig()
    fcfg = fastener_cfg or FastenerConfig()
    out = Path(out_dir)
    _prepare_out(out, force)
    steps = list(protocol(n_fasteners, repeats))
    variations = [
        make_fastener(fastener_rng(seed, f), fcfg, fastener_id=f).variation.to_json() for f in range(n_fasteners)
    ]
    config = {
        "format": SYNTH_FORMAT,
        "cpd_viewer_version": __version__,
        "seed": seed,
        "n_fasteners": n_fasteners,
        "repeats": repeats,
        "n_scans": len(steps),
        "scan_format": fmt,
        "units": "mm",
        "frame": "scan (camera, OpenCV: +z along the optical axis, +x image right, +y image down)",
        "scanner": asdict(scfg),
        "fastener": asdict(fcfg),
        "fastener_variations": variations,
        "manifest_columns": list(MANIFEST_COLUMNS),
    }
    _atomic_text(out / "synth_config.json", json.dumps(config, indent=2) + "\n")

    from tqdm import tqdm

    rows: list[dict[str, Any]] = []
    init_args = (seed, fcfg, scfg, str(out), fmt, truth, 1 if workers > 1 else 0)
    bar = tqdm(total=len(steps), desc="synth", unit="scan", file=sys.stderr, disable=not progress)
    try:
        if workers == 1:
            _init_worker(*init_args)
            it = map(_work, steps)
            for row in it:
                rows.append(row)
                bar.update(1)
                if on_scan:
                    on_scan(row)
        else:
            ctx = mp.get_context("spawn")  # no fork after Open3D/TBB threads exist
            with ctx.Pool(workers, initializer=_init_worker, initargs=init_args) as pool:
                for row in pool.imap(_work, steps, chunksize=1):
                    rows.append(row)
                    bar.update(1)
                    if on_scan:
                        on_scan(row)
    finally:
        bar.close()
        if workers == 1:
            from cpd_viewer.synth import camera

            camera.RAYCAST_THREADS = 0
    buf = _io.StringIO()
    wr = csv.DictWriter(buf, fieldnames=list(MANIFEST_COLUMNS), lineterminator="\n")
    wr.writeheader()
    wr.writerows(rows)
    manifest = out / "manifest.csv"
    _atomic_text(manifest, buf.getvalue())
    return manifest


def read_manifest(path: str | os.PathLike[str]) -> list[dict[str, str]]:
    """The rows of a ``manifest.csv`` (strings, as written)."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))
