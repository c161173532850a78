"""The structured-light camera: pinhole camera + projector, ray cast against the part meshes.

Scan frame = the camera's OpenCV frame (``docs/design.md``): origin at the optical centre, +z
along the optical axis, +x image right, +y image down. One ray per pixel centre.

What a real structured-light sensor does and this renderer reproduces:

* exact occlusion: the first surface along each camera ray (Open3D ``RaycastingScene``);
* projector shadows: a point is measured only if the projector (offset by the baseline along scan
  +x) lights it too -- a second, occlusion-only ray cast from the point towards the projector;
* dropout on steep surfaces: the probability rises (quadratically) once the incidence angle, at
  the camera or at the projector, passes ``dropout_start_deg``;
* depth noise along the ray (Gaussian, sigma per scan);
* flying pixels: at depth discontinuities some pixels return a mix of the two depths;
* a handful of random outliers.

Hits on the clip's tube wall are moved (Newton along the ray) onto the exact tube of radius r
around the dense centerline polyline, with the analytic normal, so the faceting of the tube mesh
(<= 0.008 mm) does not show in the scan; planar hits keep Embree's float32 distance (5e-5 mm rms).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import trimesh

from cpd_viewer.synth.config import ScannerConfig
from cpd_viewer.synth.geometry import PART_ID, PARTS
from cpd_viewer.types import Points, Transform, invert_transform

if TYPE_CHECKING:
    import open3d as o3d


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics (pixels); the image is ``height`` x ``width``."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_config(cls, cfg: ScannerConfig) -> PinholeCamera:
        h, w = cfg.image_shape
        f = cfg.focal_px * cfg.scale
        return cls(width=w, height=h, fx=f, fy=f, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def ray_directions(self) -> np.ndarray:
        """(H, W, 3) unit ray directions through the pixel centres, scan frame."""
        u, v = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


@dataclass(frozen=True)
class RenderResult:
    """One rendered scan and its per-pixel truth (scan frame, mm)."""

    grid: npt.NDArray[np.float64]
    """(H, W, 3) measured points, NaN where the camera returns nothing."""
    labels: npt.NDArray[np.uint8]
    """(H, W) part label (``geometry.PARTS`` index) of each measured pixel, 0 where invalid."""
    outliers: npt.NDArray[np.bool_]
    """(H, W) True for flying pixels and random outliers (their label is the surface hit)."""
    normals: npt.NDArray[np.float32]
    """(H, W, 3) true outward unit surface normal at each measured pixel (NaN where invalid)."""
    true_points: npt.NDArray[np.float32]
    """(H, W, 3) the noise-free surface point of each measured pixel (NaN where invalid)."""
    noise_sigma_mm: float
    """Depth noise sigma used for this scan (mm)."""
    stats: dict[str, int] = field(default_factory=dict)
    """Pixel counts: hit, shadowed, dropped, flying, outliers, valid."""
    timings_s: dict[str, float] = field(default_factory=dict)
    """Wall time of each phase: scene (BVH inputs), cast (camera rays, incl. the BVH build),
    refine (exact plane/tube hits), projector (shadow rays), artefacts (dropout, noise, flying
    pixels, outliers), assemble."""


class _SceneArrays:
    """Open3D's ray-casting scene over all meshes, with the part label of each geometry."""

    def __init__(self, meshes: dict[str, list[trimesh.Trimesh]]) -> None:
        import open3d as o3d  # ray casting only

        self.scene = o3d.t.geometry.RaycastingScene()
        labels: list[int] = []
        self.rod_geometry: list[int] = []
        self.rod_segments = 0
        for name, lst in meshes.items():
            if name not in PART_ID:
                raise ValueError(f"unknown part {name!r}; parts are {PARTS}")
            for m in lst:
                v = np.asarray(m.vertices, np.float32)
                f = np.asarray(m.faces, np.uint32)
                gid = self.scene.add_triangles(_tensor(v), _tensor(f))
                if gid != len(labels):
                    raise RuntimeError("open3d geometry ids are not sequential")
                labels.append(PART_ID[name])
                if name == "rod":
                    self.rod_geometry.append(gid)
                    # tube_meshes: V = M * n ring vertices, F = 2 (M - 1) n faces -> n = V - F / 2
                    self.rod_segments = len(v) - len(f) // 2
        self.labels = np.array(labels + [0], np.uint8)
        """Part label per geometry id (the last entry for misses)."""


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of two (N, 3) arrays."""
    return np.einsum("ij,ij->i", a, b)


def _rotate(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N, 3) rows multiplied by R (3 x 3): p @ R.T, without numpy's slow small-matrix path."""
    return p[:, 0:1] * R[:, 0] + p[:, 1:2] * R[:, 1] + p[:, 2:3] * R[:, 2]


def _tensor(a: np.ndarray) -> o3d.core.Tensor:
    """An open3d tensor holding a copy of ``a`` (same dtype and shape)."""
    import open3d as o3d  # ray casting only

    return o3d.core.Tensor(a)  # type: ignore[call-overload]  # the stub lacks the numpy constructor pybind has


def _closest_on_segments(p: np.ndarray, seg_i: np.ndarray, centerline: Points) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of ``p`` on the polyline, searching segments ``seg_i - 1 .. seg_i + 1``.

    Returns:
        (q, dist): (N, 3) closest points and (N,) distances.
    """
    a0 = centerline[:-1]
    seg = np.diff(centerline, axis=0)
    len2 = np.maximum(_dot(seg, seg), 1e-300)
    n_seg = len(seg)

    def closest(k: int) -> tuple[np.ndarray, np.ndarray]:  # on segment seg_i + k: points, squared distances
        j = np.clip(seg_i + k, 0, n_seg - 1)
        w = np.clip(_dot(p - a0[j], seg[j]) / len2[j], 0.0, 1.0)
        q = a0[j] + w[:, None] * seg[j]
        diff = p - q
        return q, _dot(diff, diff)

    q_best, d2_best = closest(-1)
    for k in (0, 1):
        q, d2 = closest(k)
        better = d2 < d2_best
        q_best[better] = q[better]
        d2_best[better] = d2[better]
    return q_best, np.sqrt(d2_best)


def _refine_on_tube(
    origin: np.ndarray,
    d: np.ndarray,
    t: np.ndarray,
    seg_i: np.ndarray,
    centerline: Points,
    radius: float,
    iterations: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Move ray hits onto the exact tube of ``radius`` around the polyline (Newton along the ray).

    Args:
        origin: (3,) ray origin. d: (N, 3) unit directions. t: (N,) approximate hit distances.
        seg_i: (N,) polyline segment of the hit facet (its ring index).
        centerline: (M, 3) polyline. radius: tube radius (mm).

    Returns:
        (t, n): refined (N,) distances and (N, 3) outward unit normals.
    """
    t = t.copy()
    for _ in range(iterations):
        p = origin + t[:, None] * d
        q, dist = _closest_on_segments(p, seg_i, centerline)
        nrm = (p - q) / np.maximum(dist, 1e-12)[:, None]
        slope = _dot(d, nrm)  # d(dist)/dt: negative on the side facing the camera
        step = np.where(slope < -0.02, -(dist - radius) / np.minimum(slope, -0.02), 0.0)
        t += np.clip(step, -0.3, 0.3)  # the facets are within 0.01 mm of the tube (0.3 mm at 88 deg)
    p = origin + t[:, None] * d
    q, dist = _closest_on_segments(p, seg_i, centerline)
    return t, (p - q) / np.maximum(dist, 1e-12)[:, None]


RAYCAST_THREADS = 0
"""Threads Open3D's ray caster may use (0 = all cores). Worker processes of a pool set 1."""

_RAY_CACHE: dict[PinholeCamera, np.ndarray] = {}


def _rays(cam: PinholeCamera) -> np.ndarray:
    """Cached (H * W, 3) unit ray directions (scan frame)."""
    d = _RAY_CACHE.get(cam)
    if d is None:
        if len(_RAY_CACHE) > 4:
            _RAY_CACHE.clear()
        d = cam.ray_directions().reshape(-1, 3)
        d.setflags(write=False)
        _RAY_CACHE[cam] = d
    return d


def _depth_edges(r_img: np.ndarray, ok: np.ndarray, jump_mm: float) -> np.ndarray:
    """(H, W) bool: valid pixels with a valid 4-neighbour whose range differs by > ``jump_mm``."""
    edge = np.zeros(r_img.shape, bool)
    with np.errstate(invalid="ignore"):
        dx = (np.abs(r_img[:, 1:] - r_img[:, :-1]) > jump_mm) & ok[:, 1:] & ok[:, :-1]
        dy = (np.abs(r_img[1:, :] - r_img[:-1, :]) > jump_mm) & ok[1:, :] & ok[:-1, :]
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    return edge


def _farthest_neighbour(r_flat: np.ndarray, ok_flat: np.ndarray, idx: np.ndarray, h: int, w: int) -> np.ndarray:
    """Range of the valid 4-neighbour of each pixel ``idx`` whose range differs most from its own."""
    i, j = np.divmod(idx, w)
    best_jump = np.zeros(len(idx))
    best_r = r_flat[idx].copy()
    for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        ii, jj = i + di, j + dj
        inside = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
        nb = np.where(inside, ii * w + jj, idx)
        valid = inside & ok_flat[nb]
        jump = np.where(valid, np.abs(r_flat[nb] - r_flat[idx]), 0.0)
        better = jump > best_jump
        best_jump = np.where(better, jump, best_jump)
        best_r = np.where(better, r_flat[nb], best_r)
    return best_r


def _scatter(values: np.ndarray, idx: np.ndarray, n: int, fill: float | bool, dtype=None) -> np.ndarray:
    """A length-``n`` array with ``values`` at ``idx`` and ``fill`` elsewhere (no copy pass when
    ``idx`` is every index, the usual case: the slab fills the field of view)."""
    dtype = dtype or values.dtype
    if len(idx) == n:
        return values.astype(dtype, copy=False)
    out = np.full((n, *values.shape[1:]), fill, dtype)
    out[idx] = values
    return out


def render(
    meshes: dict[str, list[trimesh.Trimesh]],
    T_scan_template: Transform,
    cfg: ScannerConfig,
    rng: np.random.Generator,
    *,
    rod_centerline: Points | None = None,
    rod_radius_mm: float | None = None,
    noise_sigma_mm: float | None = None,
) -> RenderResult:
    """Ray cast one structured-light scan of ``meshes``.

    Args:
        meshes: Part name (``geometry.PARTS``) -> meshes, template frame (mm). A 'rod' mesh must
            come from :func:`geometry.tube_meshes` (its face order gives each hit's ring).
        T_scan_template: (4, 4) pose of the fastener in the camera frame.
        cfg: Camera, projector and artefact settings.
        rng: Randomness for noise, dropout, flying pixels and outliers (always drawn in the same
            order, so a seed gives the same scan).
        rod_centerline: (M, 3) template-frame polyline the 'rod' tube was swept around; with
            ``rod_radius_mm`` it enables the exact-tube refinement of rod hits.
        noise_sigma_mm: Depth noise sigma; None draws it from ``cfg.noise_sigma_range_mm``.

    Returns:
        The organized scan and its per-pixel truth.
    """

    clock = [time.perf_counter()]
    timings: dict[str, float] = {}

    def lap(name: str) -> None:
        now = time.perf_counter()
        timings[name] = now - clock[0]
        clock[0] = now

    cam = PinholeCamera.from_config(cfg)
    h, w = cam.height, cam.width
    npx = h * w
    d_scan = _rays(cam)
    T_st = np.asarray(T_scan_template, float)
    T_template_scan = invert_transform(T_st)
    o = T_template_scan[:3, 3]
    d = _rotate(d_scan, T_template_scan[:3, :3])  # template frame
    sigma = float(rng.uniform(*cfg.noise_sigma_range_mm)) if noise_sigma_mm is None else float(noise_sigma_mm)

    # --- camera rays: first hit -----------------------------------------------------------------
    sc = _SceneArrays(meshes)
    lap("scene")
    rays = np.empty((npx, 6), np.float32)
    rays[:, :3] = o
    rays[:, 3:] = d
    ans = sc.scene.cast_rays(_tensor(rays), nthreads=RAYCAST_THREADS)
    t32 = ans["t_hit"].numpy()
    lap("cast")
    hi = np.flatnonzero(np.isfinite(t32))
    everything = len(hi) == npx  # the usual case: the slab fills the field of view

    def at_hits(a: np.ndarray) -> np.ndarray:
        return a if everything else a[hi]

    dh = at_hits(d)
    gid = at_hits(ans["geometry_ids"].numpy()).astype(np.int64)
    prim = at_hits(ans["primitive_ids"].numpy())
    lab_h = sc.labels[gid]
    lap("hits")
    # Embree's float32 hit distances are good to 5e-5 mm rms (1.7e-3 max, on grazing walls):
    # far below the noise, so planar hits stay as cast; the tube's facets are refined away below.
    t_h = at_hits(t32).astype(np.float64)
    n_h = at_hits(ans["primitive_normals"].numpy()).astype(np.float64)
    n_h[_dot(dh, n_h) > 0] *= -1.0  # the side facing the camera
    # exact tube for the clip's wall
    if rod_centerline is not None and rod_radius_mm is not None and sc.rod_geometry:
        cl = np.asarray(rod_centerline, float)
        rod = np.flatnonzero(np.isin(gid, sc.rod_geometry))
        if len(rod):
            seg_i = (prim[rod].astype(np.int64) % ((len(cl) - 1) * sc.rod_segments)) // sc.rod_segments
            t_r, n_r = _refine_on_tube(o, dh[rod], t_h[rod], seg_i, cl, float(rod_radius_mm))
            t_h[rod] = t_r
            n_h[rod] = n_r
    lap("refine")
    p_h = o + t_h[:, None] * dh
    cos_cam = -_dot(dh, n_h)

    # --- projector: lit or in shadow ----------------------------------------------------------
    lit_h = cos_cam > 0
    cos_proj = cos_cam
    if cfg.projector_baseline_mm > 0 and len(hi):
        proj = T_template_scan[:3, :3] @ np.array([cfg.projector_baseline_mm, 0.0, 0.0]) + o
        vec = proj - p_h
        u = vec / np.sqrt(_dot(vec, vec))[:, None]
        cos_proj = _dot(u, n_h)
        prays = np.empty((len(hi), 6), np.float32)
        prays[:, :3] = p_h
        prays[:, 3:] = u
        occ = (
            sc.scene.test_occlusions(_tensor(prays), tnear=0.05, tfar=float("inf"), nthreads=RAYCAST_THREADS)
            .numpy()
            .astype(bool)
        )
        lit_h &= ~occ & (cos_proj > 0)
    lap("projector")

    # --- dropout on steep surfaces (camera or projector incidence) --------------------------------
    inc_deg = np.degrees(np.arccos(np.clip(np.minimum(cos_cam, cos_proj), -1.0, 1.0)))
    ramp = np.clip((inc_deg - cfg.dropout_start_deg) / (cfg.dropout_full_deg - cfg.dropout_start_deg), 0.0, 1.0)
    p_drop = cfg.dropout_base + (1.0 - cfg.dropout_base) * ramp * ramp
    hit = _scatter(np.ones(len(hi), bool), hi, npx, False)
    lit = _scatter(lit_h, hi, npx, False)
    drop = _scatter(p_drop, hi, npx, 1.0)
    keep = lit & (rng.random(npx) >= drop)

    # --- depth noise along the ray (the camera is the scan frame's origin: range = t) -----------
    r_true = _scatter(t_h, hi, npx, np.nan)
    r = r_true + rng.normal(0.0, 1.0, npx) * sigma

    # --- flying pixels at depth discontinuities -------------------------------------------------
    outlier = np.zeros(npx, bool)
    if cfg.flying_pixel_prob > 0:
        edges = _depth_edges(r_true.reshape(h, w), lit.reshape(h, w), cfg.flying_pixel_jump_mm)
        edge = np.flatnonzero(edges.ravel() & keep)
        u_fly = rng.random(len(edge))
        a_fly = rng.uniform(0.15, 0.85, len(edge))
        fly = edge[u_fly < cfg.flying_pixel_prob]
        a_fly = a_fly[u_fly < cfg.flying_pixel_prob]
        r_nb = _farthest_neighbour(r_true, lit, fly, h, w)
        r[fly] += a_fly * (r_nb - r_true[fly])
        outlier[fly] = True
    n_fly = int(outlier.sum())
    # --- random outliers ------------------------------------------------------------------------
    n_out = int(rng.poisson(cfg.outliers_per_megapixel * npx / 1e6))
    cand = np.flatnonzero(keep)
    n_out = min(n_out, len(cand))
    if n_out:
        pick = rng.choice(cand, size=n_out, replace=False)
        r[pick] += rng.uniform(-30.0, 30.0, n_out)
        outlier[pick] = True

    lap("artefacts")
    # --- assemble the organized scan ------------------------------------------------------------
    r_out = np.where(keep, r, np.nan)
    grid = r_out[:, None] * d_scan
    labels = np.where(keep, _scatter(lab_h, hi, npx, 0, np.uint8), 0).astype(np.uint8)
    normals = _scatter(_rotate(n_h, T_st[:3, :3]).astype(np.float32), hi, npx, np.nan, np.float32)
    normals[~keep] = np.nan
    true_pts = (np.where(keep, r_true, np.nan)[:, None] * d_scan).astype(np.float32)
    stats = {
        "pixels": npx,
        "hit": len(hi),
        "shadowed": int((hit & ~lit).sum()),
        "dropped": int((lit & ~keep).sum()),
        "flying": n_fly,
        "outliers": n_out,
        "valid": int(keep.sum()),
    }
    lap("assemble")
    return RenderResult(
        timings_s=timings,
        grid=grid.reshape(h, w, 3),
        labels=labels.reshape(h, w),
        outliers=(outlier & keep).reshape(h, w),
        normals=normals.reshape(h, w, 3),
        true_points=true_pts.reshape(h, w, 3),
        noise_sigma_mm=sigma,
        stats=stats,
    )


def incidence_deg(normals: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Angle (degrees) between each normal and the direction from the point to the camera (scan frame)."""
    v = -np.asarray(points, float)
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    c = np.clip((np.asarray(normals, float) * v).sum(-1), -1.0, 1.0)
    return np.degrees(np.arccos(c))
