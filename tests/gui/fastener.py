"""A small hand-made fastener (plate, block, washer + bolt head, an omega-like clip) for GUI tests.

Independent of ``cpd_viewer.synth``: a template whose parts are camera-visible surface samples,
and scans of it (camera frame, mm) with a bolt travel that grows with the angle, so features
change with the state. Small (~20-60k points) so browser tests stay fast.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cpd_viewer.template import Box, Template, save_template
from cpd_viewer.types import transform_points

NOMINAL = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 600], [0, 0, 0, 1]], dtype=float)


def _grid(x0, x1, y0, y1, z, step):
    xs = np.arange(x0, x1 + 1e-9, step)
    ys = np.arange(y0, y1 + 1e-9, step)
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)


def _disk(r0, r1, z, step):
    p = _grid(-r1, r1, -r1, r1, z, step)
    r = np.hypot(p[:, 0], p[:, 1])
    return p[(r <= r1) & (r >= r0)]


def _cyl_wall(r, z0, z1, step):
    n = int(2 * np.pi * r / step)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    zs = np.arange(z0, z1 + 1e-9, step)
    A, Z = np.meshgrid(a, zs)
    return np.stack([r * np.cos(A.ravel()), r * np.sin(A.ravel()), Z.ravel()], axis=1)


def parts(step: float = 1.0, travel_mm: float = 0.0) -> dict[str, np.ndarray]:
    """Template-frame part surfaces; bolt head and washer move down by ``travel_mm``."""
    plate = _grid(-90, 90, -95, 120, 0.0, step)
    plate = plate[np.hypot(plate[:, 0], plate[:, 1]) > 26]
    block = _grid(-45, 45, 18, 40, 20.0, step)
    washer = _disk(12.5, 26, 20.0 - travel_mm, step)
    head = np.concatenate([_disk(0, 18, 34.0 - travel_mm, step), _cyl_wall(18, 24 - travel_mm, 34 - travel_mm, step)])
    return {"bolt": np.concatenate([washer, head]), "base_plate": plate, "insulation_block": block}


def clip_path(travel_mm: float = 0.0, n: int = 600) -> np.ndarray:
    """(n, 3) clip centerline (template frame): toe L -> rear arc L -> middle arch -> mirror."""
    half = []
    # Left arm: toe (-62, 58) back to (-66, -45).
    t = np.linspace(0, 1, 80)
    half.append(np.stack([-62 - 4 * t, 58 - 103 * t, 9 + 3 * t], 1))
    # Rear arc: U-turn centred (-42, -45), radius 24, from x = -66 round to x = -18.
    a = np.linspace(np.pi, 2 * np.pi, 80)
    half.append(np.stack([-42 + 24 * np.cos(a), -45 + 24 * np.sin(a), np.full_like(a, 12.0)], 1))
    # Inner leg: (-18, -45) forward to (-18, 10), sinking with the bolt under the washer.
    t = np.linspace(0, 1, 60)
    half.append(np.stack([np.full_like(t, -18.0), -45 + 55 * t, 12 + 2 * t - travel_mm * np.clip(2 * t, 0, 1)], 1))
    # Middle arch: (-18, 10) up to the apex (0, 36) above the block; it sinks with the bolt too.
    t = np.linspace(0, 1, 60)
    z0, z1 = 14 - travel_mm, 30 - 0.6 * travel_mm
    half.append(np.stack([-18 + 18 * t, 10 + 26 * np.sin(t * np.pi / 2), z0 + (z1 - z0) * np.sin(t * np.pi / 2)], 1))
    left = np.concatenate(half)
    right = left[::-1] * np.array([-1, 1, 1])
    path = np.concatenate([left, right[1:]])
    # Resample evenly by arc length.
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    q = np.linspace(0, s[-1], n)
    return np.stack([np.interp(q, s, path[:, d]) for d in range(3)], 1)


def tube_points(path: np.ndarray, radius: float, step: float, rng: np.random.Generator) -> np.ndarray:
    """Camera-visible (upper) half of a tube around ``path`` (template frame, +z towards the camera)."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    m = int(s[-1] / step) * int(np.pi * radius / step)
    u = rng.uniform(0, s[-1], m)
    c = np.stack([np.interp(u, s, path[:, d]) for d in range(3)], 1)
    tan = np.stack([np.interp(u, s[:-1], np.diff(path[:, d]) / np.maximum(seg, 1e-9)) for d in range(3)], 1)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    e1 = np.cross(tan, [0, 0, 1.0])
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-9)
    e2 = np.cross(e1, tan)  # roughly +z
    ang = rng.uniform(0, np.pi, m)
    nrm = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
    return c + radius * nrm


def make_template(out_dir: str | Path | None = None) -> Template:
    """The hand-made template; written to ``out_dir`` when given (and loadable with load_template)."""
    p = parts(step=1.5)
    tpl = Template(
        name="handmade",
        rod_radius_mm=6.5,
        thread_pitch_mm=3.0,
        max_angle_deg=270,
        nominal_T_scan_template=NOMINAL.copy(),
        parts=p,
        registration_parts=("bolt", "base_plate", "insulation_block"),
        roi=Box("roi", np.array([-110.0, -100, -5]), np.array([110.0, 85, 70])),
        crop_boxes=(
            Box("bolt", np.array([-27.0, -27, 15]), np.array([27.0, 27, 40])),
            Box("base_plate", np.array([-95.0, -100, -5]), np.array([95.0, 125, 2.5])),
            Box("insulation_block", np.array([-46.0, 17, 2.5]), np.array([46.0, 41, 21.5])),
        ),
        bolt_top_box=Box("bolt_top", np.array([-15.0, -15, 28]), np.array([15.0, 15, 37])),
    )
    if out_dir is not None:
        save_template(tpl, out_dir)
    return tpl


def make_scan(angle_deg: float, seed: int = 0, *, step: float = 0.7, noise: float = 0.03) -> np.ndarray:
    """(N, 3) scan-frame points of the fastener at ``angle_deg``, with pose jitter and noise."""
    rng = np.random.default_rng(seed)
    travel = 3.0 * angle_deg / 360.0
    p = parts(step=step, travel_mm=travel)
    clip = tube_points(clip_path(travel), 6.5, step * 0.8, rng)
    pts = np.concatenate([p["bolt"], p["base_plate"], p["insulation_block"], clip])
    pts = pts + rng.normal(0, 0.15, pts.shape) * np.array([1, 1, 0]) * step  # break the grid regularity
    a = np.radians(rng.uniform(-2, 2))
    T = NOMINAL.copy()
    J = np.eye(4)
    J[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    J[:2, 3] = rng.uniform(-3, 3, 2)
    out = transform_points(T @ J, pts)
    return out + rng.normal(0, noise, out.shape)


ANGLES = (0, 45, 90, 135, 180, 225, 270)


def build_workspace(
    root: Path,
    *,
    fasteners: int = 3,
    labelled: int = 2,
    step: float = 1.3,
    features: bool = True,
    train: bool = True,
    feature_set: str = "cpd",
) -> Path:
    """A workspace of hand-made scans: ``fasteners`` x 7 states, the first ``labelled`` labelled.

    The model's feature set is the paper's 'cpd' by default: the hand-made template has no
    insulation-block geometry for the arch-gap sets.
    """
    from cpd_viewer.config import PipelineConfig, config_with
    from cpd_viewer.io import write_ply
    from cpd_viewer.workspace import TrainingSettings, Workspace

    src = root.parent / f"{root.name}_src"
    src.mkdir(parents=True, exist_ok=True)
    make_template(src / "tpl")
    rows = ["scan,fastener_id,angle_deg,state,direction,repeat"]
    for f in range(fasteners):
        for i, a in enumerate(ANGLES):
            name = f"f{f:02d}_{i:02d}_{a:03d}.ply"
            write_ply(src / name, make_scan(a, seed=1000 * f + i, step=step))
            rows.append(f"{name},f{f:02d},{a},{i + 1},{'tighten' if i % 2 == 0 else 'loosen'},0")
    (src / "manifest.csv").write_text("\n".join(rows) + "\n")
    cfg = config_with(PipelineConfig(), ["features.p=200"])
    ws = Workspace.init(
        root,
        template=src / "tpl",
        cfg=cfg,
        features=feature_set,
        training=TrainingSettings(n_members=2, cv_folds=3, max_iter=60),
    )
    keep = {f"f{f:02d}" for f in range(labelled)}
    ws.import_manifest(src / "manifest.csv", label=lambda r: r["fastener_id"] in keep)
    if features:
        ws.compute_features(workers=1)
    if train:
        ws.retrain()
    ws.close()
    return root
