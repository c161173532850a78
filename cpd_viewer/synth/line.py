"""A synthetic line: N sleepers x 4 fasteners scanned in two inspections (``cpd-viewer synth --line``).

Layout of ``out_dir``::

    line.json                    the spec, the seed and every fastener's truth per inspection
    inspection-1/manifest.csv    one row per scan: the scan, its inspection and time, its position
    inspection-1/L1_km12.000000_s0000_left_field.ply ...
    inspection-2/...             the same fasteners months later: a few loosened

Positions: sleeper ``s`` lies at ``km0 + s * spacing_m / 1000``; each has 4 fasteners, one on
each side of each rail (``side`` left/right rail, ``position`` field/gauge). Every fastener is
its own manufactured part (``make_fastener`` with its own variation) scanned with its own pose
jitter and noise in each inspection.

States (first inspection): mostly fully tight (270 degrees), some loose (0-225, reached by
loosening), a few scans that fail: a missing clip (the pipeline cannot find it: a real finding)
or a truncated file (the read fails). Second inspection: the same bolts, except a few that
loosened (turned back by one state, or by more than one: the alerts of the track manager's
view), and failures drawn anew (never on a fastener that loosens, so its alert shows). The truth
(``true_angle_deg``, ``true_state``, ``failure``, ``loosened_states``) is in the manifest
columns; nothing there is a label (no ``angle_deg`` column), so importing a line never labels it.

Deterministic from the seed whatever the number of worker processes.
"""

from __future__ import annotations

import csv
import io as _io
import json
import multiprocessing as mp
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cpd_viewer.atomic import write_bytes, write_text
from cpd_viewer.errors import CpdError
from cpd_viewer.synth.config import FastenerConfig, ScannerConfig

LINE_FORMAT = "cpd_viewer.synth.line/2"
"""Version of line.json and the manifests (2: reference_angle_deg)."""
SEATS: tuple[tuple[str, str], ...] = (("left", "field"), ("left", "gauge"), ("right", "gauge"), ("right", "field"))
"""The 4 fasteners of a sleeper: (side, position), in line order."""
FAILURES: tuple[str, ...] = ("missing-clip", "truncated")
INSPECTION_TIMES: tuple[str, ...] = ("2026-03-02T08:00:00Z", "2026-06-01T08:00:00Z")
LOOSE_ANGLES: tuple[int, ...] = (0, 45, 90, 135, 180, 225)

MANIFEST_COLUMNS: tuple[str, ...] = (
    "scan", "inspection", "inspected_at", "line", "track", "km", "sleeper", "side", "position", "fastener_id",
    "reference", "reference_angle_deg", "true_angle_deg", "true_state", "true_direction", "failure", "loosened_states",
)  # fmt: skip
"""A line manifest's columns: the first twelve are what ``cpd-viewer batch`` reads; the rest is
the synthetic truth (kept as scan metadata). The first inspection's working scans are the
fasteners' reference scans, of known state (``reference_angle_deg``: the installation record)."""


@dataclass(frozen=True)
class LineSpec:
    """What to synthesise."""

    sleepers: int = 10
    """Sleepers (4 fasteners each)."""
    km0: float = 12.0
    """Kilometre point of the first sleeper (km)."""
    spacing_m: float = 0.6
    """Sleeper spacing (m)."""
    line: str = "L1"
    track: str = "1"
    loose_fraction: float = 0.1
    """Fasteners loose in the first inspection."""
    failure_fraction: float = 0.04
    """Scans that fail, per inspection (at least one when > 0)."""
    loosened_fraction: float = 0.08
    """Fasteners that loosen before the second inspection (at least two when > 0: one by one
    state, one by more)."""
    inspections: int = 2
    """1 or 2."""

    def __post_init__(self) -> None:
        if self.sleepers < 1:
            raise ValueError(f"sleepers must be >= 1, got {self.sleepers}")
        if self.inspections not in (1, 2):
            raise ValueError(f"inspections must be 1 or 2, got {self.inspections}")
        for name in ("loose_fraction", "failure_fraction", "loosened_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if self.spacing_m <= 0:
            raise ValueError(f"spacing_m must be > 0, got {self.spacing_m}")

    @property
    def n_fasteners(self) -> int:
        """4 per sleeper."""
        return 4 * self.sleepers


@dataclass(frozen=True)
class LineScanJob:
    """One scan of the line (what a worker renders)."""

    fastener: int
    inspection: int
    """1 or 2."""
    angle_deg: int
    direction: str
    failure: str
    """'' or one of ``FAILURES``."""
    name: str


def _count(frac: float, n: int, at_least: int = 1) -> int:
    return 0 if frac <= 0 else min(n, max(at_least, round(frac * n)))


def plan(spec: LineSpec, seed: int) -> dict[int, list[dict[str, Any]]]:
    """Every fastener's state per inspection: inspection -> list (by fastener) of
    ``{"angle_deg", "direction", "failure", "loosened_states"}``. Deterministic from the seed."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(7001,)))
    n = spec.n_fasteners
    order = rng.permutation(n)
    n_loose = _count(spec.loose_fraction, n)
    loose = set(order[:n_loose].tolist())
    first = []
    for f in range(n):
        if f in loose:
            first.append({"angle_deg": int(rng.choice(LOOSE_ANGLES)), "direction": "loosen"})
        else:
            first.append({"angle_deg": 270, "direction": "tighten"})
    out = {1: first}
    drops: dict[int, int] = {}
    if spec.inspections == 2:
        tight = [int(f) for f in order[n_loose:]]
        k = min(len(tight), _count(spec.loosened_fraction, n, at_least=2))
        drops = {f: (1 if i == 0 else int(rng.integers(2, 7))) for i, f in enumerate(tight[:k])}
        second = []
        for f in range(n):
            s = dict(first[f])
            if f in drops:
                s = {"angle_deg": 270 - 45 * drops[f], "direction": "loosen"}
            s["loosened_states"] = drops.get(f, 0)
            second.append(s)
        out[2] = second
    free = [f for f in range(n) if f not in drops]  # the loosened ones show their alerts: their scans work
    for i, states in out.items():
        frng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(7002, i)))
        n_fail = min(len(free), _count(spec.failure_fraction, n))
        failing: list[int] = [int(x) for x in frng.choice(free, size=n_fail, replace=False)] if n_fail else []
        for j, f in enumerate(sorted(int(x) for x in failing)):
            states[f]["failure"] = FAILURES[(j + i - 1) % len(FAILURES)]
        for s in states:
            s.setdefault("failure", "")
            s.setdefault("loosened_states", 0)
    return out


def position_of(spec: LineSpec, fastener: int) -> dict[str, Any]:
    """The position columns of fastener ``fastener`` (0-based, 4 per sleeper, line order)."""
    sleeper, seat = divmod(fastener, 4)
    side, pos = SEATS[seat]
    km = spec.km0 + sleeper * spec.spacing_m / 1000.0
    return {
        "line": spec.line,
        "track": spec.track,
        "km": round(km, 6),
        "sleeper": sleeper,
        "side": side,
        "position": pos,
    }


def scan_name(spec: LineSpec, fastener: int, fmt: str) -> str:
    """``L1_km12.000600_s0001_left_field.ply``."""
    p = position_of(spec, fastener)
    return f"{p['line']}_km{p['km']:.6f}_s{p['sleeper']:04d}_{p['side']}_{p['position']}.{fmt}"


# --- worker side ---------------------------------------------------------------------------------

_W: dict[str, Any] = {}


def _init(seed: int, fcfg: FastenerConfig, scfg: ScannerConfig, out: str, fmt: str, threads: int) -> None:
    from cpd_viewer.synth import camera

    camera.RAYCAST_THREADS = threads
    _W.clear()
    _W.update(seed=seed, fcfg=fcfg, scfg=scfg, out=Path(out), fmt=fmt)


def _render(job: LineScanJob) -> tuple[int, int, int]:
    """Render and write one scan; returns (fastener, inspection, n_points)."""
    from cpd_viewer.io import write_npy, write_pcd, write_ply
    from cpd_viewer.scan import Scan
    from cpd_viewer.synth.camera import render
    from cpd_viewer.synth.scanner import (
        fastener_rng,
        make_fastener,
        nominal_T_scan_template,
        pose_jitter,
    )

    seed, fcfg, scfg, fmt = _W["seed"], _W["fcfg"], _W["scfg"], _W["fmt"]
    fa = make_fastener(fastener_rng(seed, job.fastener), fcfg, fastener_id=job.fastener)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(job.fastener, 7100 + job.inspection)))
    e = fcfg.angle_error_deg
    true_angle = float(job.angle_deg + (rng.uniform(-e, e) if e > 0 else 0.0))
    T_jit, _ = pose_jitter(rng, scfg)
    T = nominal_T_scan_template(scfg.standoff_mm) @ T_jit
    st = fa.state(true_angle, job.direction)
    meshes = dict(st.meshes)
    if job.failure == "missing-clip":  # the clip fell off: the rod and its ends are not there
        meshes = {k: v for k, v in meshes.items() if k not in ("rod", "rod_end")}
    res = render(
        meshes,
        T,
        scfg,
        rng,
        rod_centerline=st.centerline if "rod" in meshes else None,
        rod_radius_mm=st.rod_radius_mm if "rod" in meshes else None,
    )
    path = _W["out"] / f"inspection-{job.inspection}" / job.name
    grid = res.grid.astype(np.float32)
    scan = Scan.from_organized(res.grid, format="synth (organized)", units_reason="synthetic (mm)")
    if fmt == "ply":
        write_ply(path, scan.points.astype(np.float32))
    elif fmt == "pcd":
        write_pcd(path, grid)
    else:
        write_npy(path, grid)
    if job.failure == "truncated":  # the file was cut short in transfer: the read must fail
        data = path.read_bytes()
        write_bytes(path, data[: max(64, len(data) // 3)])
    return job.fastener, job.inspection, int(scan.n_points)


# --- driver --------------------------------------------------------------------------------------


def generate_line(
    out_dir: str | os.PathLike[str],
    spec: LineSpec | None = None,
    *,
    seed: int = 0,
    scanner_cfg: ScannerConfig | None = None,
    fastener_cfg: FastenerConfig | None = None,
    fmt: str = "ply",
    workers: int = 2,
    force: bool = False,
    progress: bool = True,
) -> list[Path]:
    """Write a synthetic line (see the module docstring); returns the manifests, one per inspection.

    Args:
        out_dir: Output directory (created; must be empty unless ``force``).
        spec: Sleepers, positions and the mix of states (default ``LineSpec()``).
        seed: Everything is derived from it.
        scanner_cfg, fastener_cfg: The camera and the fastener family (defaults when None).
        fmt: 'ply', 'pcd' or 'npy' (as ``synth.dataset.generate``).
        workers: Processes (1 runs in this process); the files do not depend on it.
        force: Replace a previous line in ``out_dir``.
        progress: A tqdm bar on stderr.

    Raises:
        CpdError: ``out_dir`` is not empty (without ``force``) or not a directory.
        ValueError: A bad format or worker count.
    """
    from cpd_viewer.synth.dataset import FORMATS

    spec = spec or LineSpec()
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    scfg = scanner_cfg or ScannerConfig()
    fcfg = fastener_cfg or FastenerConfig()
    out = Path(out_dir)
    _prepare(out, force)
    states = plan(spec, seed)
    jobs = [
        LineScanJob(f, i, s["angle_deg"], s["direction"], s["failure"], scan_name(spec, f, fmt))
        for i, per in states.items()
        for f, s in enumerate(per)
    ]
    for i in states:
        (out / f"inspection-{i}").mkdir(parents=True, exist_ok=True)

    from tqdm import tqdm

    n_points: dict[tuple[int, int], int] = {}
    args = (seed, fcfg, scfg, str(out), fmt, 1 if workers > 1 else 0)
    bar = tqdm(total=len(jobs), desc="synth line", unit="scan", file=sys.stderr, disable=not progress)
    try:
        if workers == 1:
            _init(*args)
            for f, i, n in map(_render, jobs):
                n_points[(f, i)] = n
                bar.update(1)
        else:
            ctx = mp.get_context("spawn")  # no fork after Open3D/TBB threads exist
            with ctx.Pool(workers, initializer=_init, initargs=args) as pool:
                for f, i, n in pool.imap_unordered(_render, jobs, chunksize=1):
                    n_points[(f, i)] = n
                    bar.update(1)
    finally:
        bar.close()
        if workers == 1:
            from cpd_viewer.synth import camera

            camera.RAYCAST_THREADS = 0
    manifests = []
    for i, per in states.items():
        buf = _io.StringIO()
        wr = csv.DictWriter(buf, fieldnames=list(MANIFEST_COLUMNS), lineterminator="\n")
        wr.writeheader()
        for f, s in enumerate(per):
            pos = position_of(spec, f)
            wr.writerow({
                "scan": scan_name(spec, f, fmt), "inspection": f"inspection-{i}",
                "inspected_at": INSPECTION_TIMES[i - 1], **pos, "km": f"{pos['km']:.6f}",
                "fastener_id": f"{spec.line}-{spec.track}-f{f:05d}", "reference": int(i == 1 and not s["failure"]),
                "reference_angle_deg": s["angle_deg"] if i == 1 and not s["failure"] else "",
                "true_angle_deg": s["angle_deg"], "true_state": s["angle_deg"] // 45 + 1,
                "true_direction": s["direction"], "failure": s["failure"], "loosened_states": s["loosened_states"],
            })  # fmt: skip
        manifests.append(write_text(out / f"inspection-{i}" / "manifest.csv", buf.getvalue()))
    info = {
        "format": LINE_FORMAT,
        "seed": seed,
        "spec": asdict(spec),
        "scan_format": fmt,
        "scanner": asdict(scfg),
        "fastener": asdict(fcfg),
        "inspections": {f"inspection-{i}": per for i, per in states.items()},
        "points": {f"inspection-{i}/{scan_name(spec, f, fmt)}": n for (f, i), n in sorted(n_points.items())},
    }
    write_text(out / "line.json", json.dumps(info, indent=1) + "\n")
    return manifests


def _prepare(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise CpdError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise CpdError(f"{out}: directory is not empty (use --force to replace its synthetic line)")
        if not (out / "line.json").is_file():
            raise CpdError(f"{out}: not a synthetic line (no line.json); refusing to delete anything")
        import shutil

        (out / "line.json").unlink()
        for sub in out.glob("inspection-*"):
            if sub.is_dir():
                shutil.rmtree(sub)
    out.mkdir(parents=True, exist_ok=True)


__all__ = [
    "FAILURES",
    "LINE_FORMAT",
    "MANIFEST_COLUMNS",
    "SEATS",
    "LineSpec",
    "generate_line",
    "plan",
    "position_of",
    "scan_name",
]
