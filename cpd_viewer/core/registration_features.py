"""The 'features' registration method's steps (see ``core.registration``): the plate plane first,
the bolt head's top in the plate frame, the plate refitted around that axis until it settles,
then the yaw from the plate's outline. All in the nominal template frame N
(``p_N = T_nom^-1 p_scan``) or frames derived from it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from cpd_viewer.config import RegistrationConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import DiagnosticsBuilder
from cpd_viewer.types import Points, Transform, rotation_about

if TYPE_CHECKING:
    from cpd_viewer.core.registration import RegistrationModel


def _rot_z_to(n: np.ndarray) -> np.ndarray:
    """The smallest rotation taking +z to the unit vector ``n``."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, n)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.eye(3) if n[2] > 0 else np.diag([1.0, -1.0, -1.0])
    return rotation_about(v, float(np.arctan2(s, float(z @ n))))


def _frame(T: Transform) -> tuple[np.ndarray, np.ndarray]:
    return np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])


def _find_axis(
    src: Points,
    T_frame: Transform,
    model: RegistrationModel,
    search_mm: float,
    centre: tuple[float, float] = (0.0, 0.0),
    window_mm: float = 0.75,
    max_tilt_deg: float | None = None,
) -> tuple[np.ndarray, float, int, float] | str:
    """Centre (x, y) and height of the axis part's flat top in the frame ``T_frame`` (scan <-
    frame), its point count and the RMS radius of those points relative to a full disk's; or
    why it was not found.

    Plateaus are the peaks of the height histogram within ``search_mm`` + the top's radius of
    ``centre`` (the bolt head's top, the washer, ...); the highest one that is a full disk of the
    top's radius wins. In the plate frame (z along the plate normal) the top is level, so a
    narrow ``window_mm`` takes the flat top and nothing of a chamfer or the head's rim, and a
    top tilted more than ``max_tilt_deg`` in it says the frame is not the plate's."""
    assert model.axis_top_z is not None
    R = model.axis_top_radius_mm
    zt = model.axis_top_z
    Rn, tn = _frame(T_frame)
    cand = kernels.cylinder_select(
        src,
        Rn,
        tn,
        float(centre[0]),
        float(centre[1]),
        0.0,
        R + search_mm,
        zt - model.axis_travel_mm - 8.0,
        zt + 8.0,
        1,
    )
    if len(cand) < 30:
        return f"no points at the bolt top's height within {search_mm + R:.0f} mm of the expected bolt axis"
    lo = float(cand[:, 2].min())
    hist = np.bincount(((cand[:, 2] - lo) / 0.5).astype(np.int64))
    smooth = hist + np.r_[hist[1:], 0] + np.r_[0, hist[:-1]]
    pad = np.r_[-1, smooth, -1]
    peaks = [
        b
        for b in range(len(smooth))
        if smooth[b] >= 0.25 * smooth.max() and smooth[b] >= pad[b] and smooth[b] > pad[b + 2]
    ]
    reason = "no flat plateau at the bolt top's height"
    for b in sorted(peaks, reverse=True)[:4]:
        found = _disk_at(cand, lo + 0.5 * (b + 0.5), R, window_mm, max_tilt_deg)
        if isinstance(found, str):
            reason = found
            continue
        if 0.85 < found[3] < 1.1:
            return found
        reason = f"the plateau found is not a full disk of radius {R:.1f} mm (radial fill {found[3]:.2f})"
    return reason


def _disk_at(
    cand: Points, z_level: float, R: float, window_mm: float = 0.75, max_tilt_deg: float | None = None
) -> tuple[np.ndarray, float, int, float] | str:
    """The disk of radius R at height ~z_level in ``cand``: centre, height, points, radial fill."""
    top = cand[np.abs(cand[:, 2] - z_level) < 1.0]
    if len(top) < 30:
        return "no flat plateau at the bolt top's height"
    z_level = float(np.median(top[:, 2]))
    top = cand[np.abs(cand[:, 2] - z_level) < window_mm]
    if len(top) < 30:
        return "no flat plateau at the bolt top's height"
    # Centroid of the plateau points within R + 3 of the centre (the whole top, nothing else at
    # that height nearby), re-centred until it settles. (A circle smaller than the top would
    # leave any centre inside it a fixed point.)
    c = np.median(top[:, :2], axis=0)
    r_out = R + 3.0
    sel = top
    for _ in range(10):
        d2 = ((top[:, :2] - c) ** 2).sum(axis=1)
        sel = top[d2 < r_out**2]
        if len(sel) < 30:
            return "the plateau at the bolt top's height is not a disk of the bolt's size"
        c_new = sel[:, :2].mean(axis=0)
        moved = float(np.linalg.norm(c_new - c))
        c = c_new
        if moved < 0.001:
            break
    rms_r = float(np.sqrt(((sel[:, :2] - c) ** 2).sum(axis=1).mean()))
    fill = rms_r / (R / np.sqrt(2.0))  # 1 for a full disk of the template's radius
    # A disk ends at its radius: few plateau points in a ring just outside it.
    d2 = ((top[:, :2] - c) ** 2).sum(axis=1)
    ring = int(((d2 > (R + 3.0) ** 2) & (d2 < (R + 7.0) ** 2)).sum())
    if ring > 0.2 * len(sel) * ((R + 7.0) ** 2 - (R + 3.0) ** 2) / R**2:
        return "the plateau at the bolt top's height extends beyond the bolt head (not the bolt?)"
    if max_tilt_deg is not None:
        # The head's top is parallel to the plate: in a true plate frame it is level. (A slab of
        # a tilted plane is still that plane: the fit sees the tilt even through a narrow window.)
        A = np.c_[sel[:, 0] - c[0], sel[:, 1] - c[1], np.ones(len(sel))]
        ab = np.linalg.lstsq(A, sel[:, 2], rcond=None)[0][:2]
        tilt = float(np.degrees(np.arctan(np.hypot(*ab))))
        if tilt > max_tilt_deg:
            return f"the bolt top is tilted {tilt:.1f} degrees from the plane taken for the base plate"
    return _rim_centre(sel, c, R), float(np.median(sel[:, 2])), len(sel), fill


def _rim_centre(sel: Points, c: np.ndarray, R: float, n_bins: int = 90) -> np.ndarray:
    """The top's centre from its rim: the outermost plateau point in each of ``n_bins`` angular
    sectors about ``c``, a trimmed least-squares circle through them.

    The centroid of the plateau is biased where the rim loses pixels on one side only (flying
    pixels next to the lit washer, none next to the head's shadow: 0.05 mm on the WJ-8 head);
    the outermost point of a sector survives a few lost rim pixels. Falls back to ``c`` when too
    few sectors are filled or the circle disagrees with ``c`` by more than 1 mm."""
    d = sel[:, :2] - c
    ang = np.arctan2(d[:, 1], d[:, 0])
    r = np.hypot(d[:, 0], d[:, 1])
    b = np.minimum(((ang + np.pi) / (2 * np.pi) * n_bins).astype(np.int64), n_bins - 1)
    order = np.lexsort((-r, b))
    first = np.r_[True, b[order][1:] != b[order][:-1]]
    rim = sel[order[first], :2]
    if len(rim) < 0.7 * n_bins:
        return c
    keep = np.ones(len(rim), bool)
    cc = c.copy()
    for _ in range(4):
        q = rim[keep]
        A = np.c_[2 * q, np.ones(len(q))]  # x^2 + y^2 = 2 a x + 2 b y + k
        sol = np.linalg.lstsq(A, (q**2).sum(axis=1), rcond=None)[0]
        cc = sol[:2]
        rad = np.sqrt(max(sol[2] + cc @ cc, 0.0))
        res = np.hypot(*(rim - cc).T) - rad
        sigma = 1.4826 * float(np.median(np.abs(res[keep]))) + 1e-3
        new = np.abs(res) < 3.0 * sigma
        if (new == keep).all() or new.sum() < 0.5 * n_bins:
            break
        keep = new
    if not np.isfinite(cc).all() or float(np.linalg.norm(cc - c)) > 1.0 or abs(rad - R) > 0.25 * R:
        return c
    return cc


def _fit_plate(
    src: Points, T_nom: Transform, c: np.ndarray, z_top: float, model: RegistrationModel
) -> tuple[np.ndarray, int, float] | str:
    """Plane z = a x + b y + d (nominal frame) of the base-plate top around the axis: (a, b, d),
    inliers, RMS residual."""
    assert model.axis_top_z is not None
    # The top sits axis_top_z above the plate, minus up to axis_travel_mm of sinking.
    z0 = z_top - model.axis_top_z + 0.5 * model.axis_travel_mm
    r_lo, r_hi = model.plane_radius_mm
    r_lo = max(r_lo + 2.0, model.axis_top_radius_mm + 2.0)
    band = 0.5 * model.axis_travel_mm + 4.0
    Rn, tn = _frame(T_nom)
    p = kernels.cylinder_select(src, Rn, tn, float(c[0]), float(c[1]), r_lo, r_hi, z0 - band, z0 + band, 1)
    if len(p) > 8000:
        p = p[:: len(p) // 8000 + 1]
    if len(p) < 50:
        return "too few points on the base plate around the bolt"
    p = p[np.abs(p[:, 2] - np.median(p[:, 2])) < 1.0]
    coef = np.zeros(3)
    rms = float("inf")
    for _ in range(5):
        if len(p) < 30:
            return "the base plate around the bolt is not planar"
        A = np.c_[p[:, 0], p[:, 1], np.ones(len(p))]
        coef = np.linalg.lstsq(A, p[:, 2], rcond=None)[0]
        res = p[:, 2] - A @ coef
        sigma = 1.4826 * float(np.median(np.abs(res)))
        rms = float(np.sqrt(np.mean(res**2)))
        keep = np.abs(res) < max(3.0 * sigma, 0.03)
        if keep.all():
            break
        p = p[keep]
    return coef, len(p), rms


def _outline_points(
    src: Points,
    T_scan_plate: Transform,
    half_extent: float,
    cell: float,
    band: float,
    high_mm: float = 2.0,
    clear_mm: float = 5.0,
) -> Points:
    """2D plate-top points (|z| < band in the plate frame) on the outer outline: in a grid cell at
    the border of the plate region, with no point higher than ``high_mm`` within ``clear_mm``
    (so the borders of taller parts and of their shadows do not count)."""
    n = int(np.ceil(2 * half_extent / cell))
    Rp, tp = _frame(T_scan_plate)
    g_plate, g_high, xy, cells = kernels.plate_grid(src, Rp, tp, -half_extent, -half_extent, cell, n, n, band, high_mm)
    # Closing (5 x 5) fills the gaps of a thinned sample (and narrow shadows) inside the plate
    # region; square filters are separable: max/min filters instead of generic morphology.
    g_p = ndimage.minimum_filter(
        ndimage.maximum_filter(g_plate.reshape(n, n), size=5, mode="constant", cval=0), size=5, mode="constant", cval=1
    )
    r = int(np.ceil(clear_mm / cell))
    g_h = ndimage.maximum_filter(g_high.reshape(n, n), size=2 * r + 1, mode="constant", cval=0)
    inner = ndimage.minimum_filter(g_p, size=3, mode="constant", cval=1)
    edge = ((g_p > 0) & (inner == 0) & (g_h == 0)).ravel()
    return np.ascontiguousarray(xy[edge[cells]])


def _seg_assign(p: Points, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest segment of each 2D point and the distance to it."""
    a = segs[:, None, :2]
    u = segs[:, None, 2:] - a
    t = np.clip(np.einsum("eij,eij->ei", p[None] - a, u) / np.einsum("eij,eij->ei", u, u), 0.0, 1.0)
    d = np.linalg.norm(p[None] - (a + t[..., None] * u), axis=2)
    k = np.argmin(d, axis=0)
    return k, d[k, np.arange(len(p))]


def _rot2(yaw_deg: float) -> np.ndarray:
    a = np.radians(yaw_deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _edge_angles(
    p: Points, segs: np.ndarray, yaw_deg: float, strip: float = 3.0, bin_mm: float = 1.0, min_bins: int = 15
) -> tuple[list[float], list[float]]:
    """Per outline edge: the angle (degrees) of a robust line through the outermost points of
    the points assigned to it (after rotating them by -yaw), and a weight (points x length^2)."""
    q = p @ _rot2(-yaw_deg).T
    k, d = _seg_assign(q, segs)
    angles: list[float] = []
    weights: list[float] = []
    for e, (ax, ay, bx, by) in enumerate(segs):
        s = q[(k == e) & (d < strip)]
        if len(s) < min_bins:
            continue
        a = np.array([ax, ay])
        L = float(np.hypot(bx - ax, by - ay))
        u = np.array([bx - ax, by - ay]) / L
        nrm = np.array([u[1], -u[0]])  # outward for a counter-clockwise hull
        t = (s - a) @ u
        o = (s - a) @ nrm
        b = np.floor(t / bin_mm).astype(np.int64)
        order = np.lexsort((-o, b))
        bs = b[order]
        first = np.empty(len(bs), bool)
        first[0] = True
        np.not_equal(bs[1:], bs[:-1], out=first[1:])
        tt, oo = t[order][first], o[order][first]
        if len(tt) < min_bins:
            continue
        slope = 0.0
        for _ in range(5):  # straight line o = slope * t + c, trimmed at 3 robust sigmas
            tm, om = tt.mean(), oo.mean()
            dt = tt - tm
            slope = float(dt @ (oo - om) / max(float(dt @ dt), 1e-12))
            res = oo - om - slope * dt
            sigma = 1.4826 * float(np.median(np.abs(res))) + 1e-3
            keep = np.abs(res) < 3.0 * sigma
            if keep.all() or keep.sum() < min_bins:
                break
            tt, oo = tt[keep], oo[keep]
        if len(tt) < min_bins or float(np.ptp(tt)) < 0.3 * L:
            continue
        angles.append(float(np.degrees(np.arctan(slope))))
        weights.append(len(tt) * L**2)
    return angles, weights


def _plate_planes(
    src: Points, T_nom: Transform, model: RegistrationModel, cfg: RegistrationConfig, max_planes: int = 3
) -> list[tuple[np.ndarray, float, int]] | str:
    """Candidates for the base plate's top plane, found before anything else: (unit normal,
    offset ``d`` of ``n . p = d``, inliers) in the nominal frame, most supported first.

    Points of a wide height band around the nominal plate (the pose may be
    ``coarse_translation_range_mm`` off and tilted up to ``max_tilt_deg``), in a ring around the
    nominal axis that leaves out the bolt and washer. Sequential MSAC: the best near-level plane
    (hypotheses within ``max_tilt_deg`` of level), refitted by trimmed least squares, its inliers
    removed, the next one... The plate is not always the best supported: with the fastener tilted,
    the rail foot's 1:4 top can be as level and as large; the caller tries them in order and keeps
    the first on which the bolt head's top is a level full disk."""
    assert model.axis_top_z is not None
    r_lo = model.axis_top_radius_mm + 10.0
    r_hi = max(model.plane_radius_mm[1], r_lo + 20.0)
    band = 5.0 + r_hi * float(np.tan(np.radians(cfg.max_tilt_deg))) + 0.25 * cfg.coarse_translation_range_mm
    Rn, tn = _frame(T_nom)
    p = kernels.cylinder_select(src, Rn, tn, 0.0, 0.0, r_lo, r_hi, -band, band, 1)
    if len(p) < 100:
        return "too few points at the base plate's height around the expected bolt"
    if len(p) > 8000:
        p = p[:: len(p) // 8000 + 1]
    rng = np.random.default_rng(0)
    cos_max = float(np.cos(np.radians(cfg.max_tilt_deg + 2.0)))
    thr = 0.6
    out: list[tuple[np.ndarray, float, int]] = []
    for _ in range(max_planes):
        if len(p) < 100:
            break
        # 300 hypotheses at once: normals of random triples, the near-level ones scored by the
        # MSAC cost over all points (one matrix product); the first of the cheapest wins.
        ijk = rng.integers(0, len(p), size=(300, 3))
        nrm_all = np.cross(p[ijk[:, 1]] - p[ijk[:, 0]], p[ijk[:, 2]] - p[ijk[:, 0]])
        ln = np.linalg.norm(nrm_all, axis=1)
        ok = ln >= 1e-6
        nrm_all = nrm_all[ok] / ln[ok, None]
        nrm_all *= np.where(nrm_all[:, 2] < 0, -1.0, 1.0)[:, None]
        level = nrm_all[:, 2] >= cos_max
        nrm_all, first = nrm_all[level], p[ijk[ok, 0][level]]
        if not len(nrm_all):
            break
        d_all = np.einsum("ij,ij->i", nrm_all, first)
        res = p @ nrm_all.T  # (points, hypotheses); in place from here: no 16 MB temporaries
        res -= d_all
        np.multiply(res, res, out=res)
        np.minimum(res, thr * thr, out=res)
        cost = res.sum(axis=0)
        b = int(np.argmin(cost))
        nrm, d = nrm_all[b], float(d_all[b])
        keep = np.abs(p @ nrm - d) < thr
        for _ in range(4):
            inl = p[keep]
            if len(inl) < 50:
                break
            c = inl.mean(axis=0)
            _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
            nrm = vt[2] if vt[2, 2] > 0 else -vt[2]
            d = float(nrm @ c)
            res = inl @ nrm - d
            sigma = 1.4826 * float(np.median(np.abs(res))) + 1e-3
            new = np.abs(p @ nrm - d) < max(3.0 * sigma, 0.05)
            if (new == keep).all():
                break
            keep = new
        if keep.sum() < 50:
            break
        out.append((nrm, d, int(keep.sum())))
        p = p[np.abs(p @ nrm - d) >= 2.0]  # this plane's points (and a margin) are done
    if not out:
        return "no level plane at the base plate's height"
    return out


def _plate_frame(n: np.ndarray, d: float, at_xy: tuple[float, float] = (0.0, 0.0)) -> Transform:
    """T_frame_plate: z along the plate normal ``n`` (``n . p = d`` in the frame), origin where
    the line through (x, y) = ``at_xy`` along ``n`` meets the plane."""
    p0 = np.array([at_xy[0], at_xy[1], 0.0])
    origin = p0 + (d - float(n @ p0)) * n
    T = np.eye(4)
    T[:3, :3] = _rot_z_to(n)
    T[:3, 3] = origin
    return T


def _axis_in_plate_frame(
    src: Points, T_nom: Transform, T_np: Transform, model: RegistrationModel, cfg: RegistrationConfig
) -> tuple[Transform, int, float, int, float, int, float] | str:
    """From a plate-plane frame ``T_np`` (nominal frame <- plate frame): find the bolt head's
    top in it (level there), refit the plate around that axis, and repeat in the corrected
    frame until the axis stops moving. Returns (T_np with its origin on the axis, top points,
    fill, plate points, plate RMS, iterations, last move) or the reason it failed."""
    search = cfg.coarse_translation_range_mm + 8.0
    n_top, fill, rms_plate, n_plate = 0, 0.0, 0.0, 0
    moved = np.inf
    it = 0
    for it in range(4):
        found = _find_axis(
            src, T_nom @ T_np, model, search, (0.0, 0.0), window_mm=0.4 if it else 0.75, max_tilt_deg=1.5
        )
        if isinstance(found, str):
            return f"bolt axis: {found}"
        c, z_top, n_top, fill = found
        plate = _fit_plate(src, T_nom @ T_np, c, z_top, model)
        if isinstance(plate, str):
            return f"plate plane: {plate}"
        (a, b, dd), n_plate, rms_plate = plate
        n_loc = np.array([-a, -b, 1.0]) / np.sqrt(a * a + b * b + 1.0)  # plate normal, plate frame
        # Where the axis (through the top's centre along the corrected normal) meets the plate.
        p0 = np.array([c[0], c[1], z_top])
        s_ = (a * p0[0] + b * p0[1] + dd - p0[2]) / (n_loc[2] - a * n_loc[0] - b * n_loc[1])
        origin = p0 + s_ * n_loc
        T_corr = np.eye(4)
        T_corr[:3, :3] = _rot_z_to(n_loc)
        T_corr[:3, 3] = origin
        T_np = T_np @ T_corr
        moved = float(np.linalg.norm(origin)) + float(np.degrees(np.arccos(np.clip(n_loc[2], -1.0, 1.0)))) * 0.1
        search = 3.0  # the axis is at the origin now: look only near it
        if moved < 0.002:
            break
    return T_np, n_top, fill, n_plate, rms_plate, it + 1, moved


def register_features(
    src: Points, T_nom: Transform, model: RegistrationModel, cfg: RegistrationConfig, diag: DiagnosticsBuilder
) -> tuple[Transform, Transform, int, bool] | None:
    """T_nominal_template (fine and coarse), iterations, converged; None after ``diag.fail``.

    Every step works in the frame of what was measured before it: the plate plane first (in the
    nominal frame), the bolt head's top in the plate frame (where it is level), the plate refitted
    around that axis, the top found again in the corrected frame, until the axis stops moving;
    then the yaw from the plate's outline in the final plate frame."""
    planes = _plate_planes(src, T_nom, model, cfg)
    if isinstance(planes, str):
        diag.fail(f"plate plane: {planes}")
        return None
    found_axis: tuple | str = "no plane tried"
    for k, (n0, d0, n_plane) in enumerate(planes):  # noqa: B007 - k, n_plane of the plane found are read below
        found_axis = _axis_in_plate_frame(src, T_nom, _plate_frame(n0, d0), model, cfg)
        if not isinstance(found_axis, str):
            break
    if isinstance(found_axis, str):
        diag.fail(found_axis)
        return None
    T_np, n_top, fill, n_plate, rms_plate, iters, moved = found_axis
    diag.metric(
        plate_plane_points=n_plane,
        plate_plane_candidate=k,
        axis_xy_mm=[round(float(v), 3) for v in T_np[:2, 3]],
        axis_top_points=n_top,
        axis_top_fill=round(fill, 3),
        plate_points=n_plate,
        plate_rms_mm=rms_plate,
        axis_iterations=iters,
        axis_last_move_mm=round(moved, 4),
    )
    Rc = T_np[:3, :3]
    origin = T_np[:3, 3]
    T_np = np.eye(4)  # nominal frame <- plate frame at yaw 0
    T_np[:3, :3] = Rc
    T_np[:3, 3] = origin

    # Spacing of the scan sample (from the top's count) sets the outline grid's cell.
    spacing = float(np.sqrt(np.pi * model.axis_top_radius_mm**2 / max(n_top, 1)))
    cell = max(cfg.outline_cell_mm, 2.2 * spacing)
    # The grid covers the outline at any yaw: its farthest vertex from the axis, plus a margin.
    half = float(np.hypot(model.outline[:, 0::2], model.outline[:, 1::2]).max()) + 10.0
    edge = _outline_points(src, T_nom @ T_np, half, cell, band=max(0.75, 3 * rms_plate))
    if len(edge) > 3000:
        edge = edge[:: len(edge) // 3000 + 1]
    diag.metric(outline_points=len(edge), outline_cell_mm=round(cell, 3))
    if len(edge) < 50:
        diag.fail("plate outline: too few points on the base plate's outer edges")
        return None
    # Coarse yaw: score the outline edges on a grid.
    rng_deg = cfg.coarse_yaw_range_deg + 3.0
    step = cfg.coarse_yaw_step_deg
    yaws = np.arange(-rng_deg, rng_deg + 0.5 * step, step)
    sub = edge[:: max(1, len(edge) // 600)]
    scores = kernels.outline_scores(np.ascontiguousarray(sub), model.outline, np.radians(yaws), 2.0 * cell + 0.5)
    y0 = float(yaws[int(np.argmax(scores))])
    fine = y0 + np.arange(-step, step + 1e-9, step / 8.0)
    fs = kernels.outline_scores(np.ascontiguousarray(sub), model.outline, np.radians(fine), cell + 0.25)
    y0 = float(fine[int(np.argmax(fs))])
    peak = float(fs.max()) / len(sub)
    diag.metric(coarse_outline_score=round(peak, 3))
    T_coarse = np.eye(4)
    T_coarse[:3, :3] = Rc @ rotation_about([0, 0, 1], np.radians(y0))
    T_coarse[:3, 3] = origin
    # Fine yaw: line fits to the edges' outermost points.
    yaw = y0
    converged = False
    it = 0
    n_edges = 0
    last = 0.0
    for it in range(1, min(cfg.max_iterations, 8) + 1):
        angles, weights = _edge_angles(edge, model.outline, yaw)
        n_edges = len(angles)
        if n_edges < 2:
            break
        delta = -float(np.average(angles, weights=weights))
        if it > 1 and delta * last < 0 and abs(delta) < 0.05:
            yaw += 0.5 * delta  # the edge points' re-binning makes it flip by ~0.01 degrees: split
            converged = True
            break
        yaw += delta
        last = delta
        if abs(delta) < 0.005:
            converged = True
            break
    diag.metric(outline_edges=n_edges)
    if n_edges < 2:
        diag.fail(f"plate outline: only {n_edges} of the plate's edges found (need 2)")
        return None
    T = np.eye(4)
    T[:3, :3] = Rc @ rotation_about([0, 0, 1], np.radians(yaw))
    T[:3, 3] = origin
    return T, T_coarse, it, converged


__all__ = ["register_features"]
