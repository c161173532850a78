"""numba kernels of the hot loops: one pass over the points where numpy would make several.

Each kernel has a plain-numpy reference (in the stage module or ``geometry``) that the tests
compare it with. ``cache=True`` keeps the compiled code beside this file, so only the first
process after an install pays the compilation (~10-20 s for all kernels); ``warm_up()`` forces
it, e.g. before a benchmark. Everything here is single-threaded: throughput comes from running
scans in parallel processes, not threads inside one scan.
"""

from __future__ import annotations

from typing import TypedDict

import numba as nb
import numpy as np


class _JitOptions(TypedDict):
    cache: bool
    nogil: bool
    fastmath: bool


_JIT: _JitOptions = {"cache": True, "nogil": True, "fastmath": False}

# --- preprocess: ROI + flying pixels on the pixel grid ---------------------------------------


@nb.njit(**_JIT)
def roi_indices(points, R, t, lo, hi, smin, smax, exact):
    """Indices of points inside the template-frame box [lo, hi] placed by (R, t) = T_scan_box.

    ``smin``/``smax`` is the scan-frame bounding box of the placed box (a cheap first test);
    ``exact`` adds the rotated test (needed when R is not axis-aligned)."""
    n = points.shape[0]
    out = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        if x < smin[0] or x > smax[0] or y < smin[1] or y > smax[1] or z < smin[2] or z > smax[2]:
            continue
        if exact:
            dx = x - t[0]
            dy = y - t[1]
            dz = z - t[2]
            ok = True
            for a in range(3):
                v = dx * R[0, a] + dy * R[1, a] + dz * R[2, a]
                if v < lo[a] or v > hi[a]:
                    ok = False
                    break
            if not ok:
                continue
        out[m] = i
        m += 1
    return out[:m]


@nb.njit(**_JIT)
def take_rows(points, idx):
    """``points[idx]`` for (N, 3) float64 points (3x faster than numpy fancy indexing)."""
    out = np.empty((idx.shape[0], 3))
    for j in range(idx.shape[0]):
        i = idx[j]
        out[j, 0] = points[i, 0]
        out[j, 1] = points[i, 1]
        out[j, 2] = points[i, 2]
    return out


@nb.njit(**_JIT)
def lattice_step_for(n, budget):
    """The step s whose lattice of rows and columns keeps about ``budget`` of n pixels (it keeps
    (2 s - 1) / s^2 of them); at least 2."""
    f = budget / max(n, 1)
    return max(2, int(np.ceil((1.0 + np.sqrt(max(1.0 - f, 0.0))) / f)))


@nb.njit(**_JIT)
def roi_flying_pixels(
    points,
    pixel_index,
    height,
    width,
    R,
    t,
    lo,
    hi,
    smin,
    smax,
    exact,
    threshold,
    min_neighbors,
    lattice_budget,
    depth,
    roi,
    q,
):
    """ROI test and flying-pixel filter of an organized scan in two passes.

    Pass 1 puts the depth of every point inside the ROI (``roi_indices``' test) into a padded
    (H + 2) x (W + 2) image; pass 2 keeps those with >= ``min_neighbors`` 8-neighbours (ROI
    points only) within ``threshold`` in depth (as ``flying_pixel_mask`` does on a depth image),
    and (``lattice_budget`` > 0) also gathers the kept points on the rows and columns that are
    multiples of ``lattice_step_for(n_roi, lattice_budget)`` (``lattice_points``).
    ``depth`` (>= (H + 2) (W + 2) float32: depth differences are compared in float32), ``roi``
    and ``q`` (>= N int32) are scratch buffers the caller may reuse (fresh memory costs a page
    fault per 4 KB).
    Returns (kept indices, number of ROI points, lattice points)."""
    n = points.shape[0]
    w = width + 2
    depth[: (height + 2) * w] = np.float32(np.nan)
    thr = np.float32(threshold)
    m = 0
    row_start = -1
    row_end = -1
    off = 0
    x0, x1, y0, y1, z0, z1 = smin[0], smax[0], smin[1], smax[1], smin[2], smax[2]
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        # (&, not `and`: one branch instead of six is ~30 % faster here)
        if not ((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= z0) & (z <= z1)):
            continue
        if exact:
            dx = x - t[0]
            dy = y - t[1]
            dz = z - t[2]
            ok = True
            for a in range(3):
                v = dx * R[0, a] + dy * R[1, a] + dz * R[2, a]
                if v < lo[a] or v > hi[a]:
                    ok = False
                    break
            if not ok:
                continue
        p = pixel_index[i]
        if p < row_start or p >= row_end:
            r = p // width
            row_start = r * width
            row_end = row_start + width
            off = (r + 1) * w + 1 - row_start  # padded index = p + off
        qq = p + off
        depth[qq] = np.float32(z)
        roi[m] = i
        q[m] = qq
        m += 1
    keep = np.empty(m, np.int64)
    nk = 0
    lattice_step = lattice_step_for(m, lattice_budget) if lattice_budget > 0 else 0
    # At most the lattice's pixels of the whole image.
    n_lat = (
        min(
            m,
            ((height + lattice_step - 1) // lattice_step) * width
            + ((width + lattice_step - 1) // lattice_step) * height,
        )
        if lattice_step > 0
        else 0
    )
    lat = np.empty((n_lat, 3))
    nl = 0
    row_start = -1
    row_end = -1
    row_ok = False
    nxt = 0
    for j in range(m):
        qq = q[j]
        d = depth[qq]
        cnt = (
            (abs(depth[qq - w - 1] - d) < thr)
            + (abs(depth[qq - w] - d) < thr)  # NaN compares False
            + (abs(depth[qq - w + 1] - d) < thr)
            + (abs(depth[qq - 1] - d) < thr)
            + (abs(depth[qq + 1] - d) < thr)
            + (abs(depth[qq + w - 1] - d) < thr)
            + (abs(depth[qq + w] - d) < thr)
            + (abs(depth[qq + w + 1] - d) < thr)
        )
        if cnt >= min_neighbors:
            i = roi[j]
            keep[nk] = i
            nk += 1
            if lattice_step > 0:
                p = pixel_index[i]
                if p < row_start or p >= row_end:
                    r = p // width
                    row_start = r * width
                    row_end = row_start + width
                    row_ok = r % lattice_step == 0
                    nxt = 0  # the next lattice column (division-free in row-major order)
                col = p - row_start
                if col < nxt - lattice_step:  # out of order: recompute
                    nxt = (col // lattice_step) * lattice_step
                while nxt < col:
                    nxt += lattice_step
                if row_ok or col == nxt:
                    lat[nl, 0] = points[i, 0]
                    lat[nl, 1] = points[i, 1]
                    lat[nl, 2] = points[i, 2]
                    nl += 1
    return keep[:nk], m, lat[:nl]


# --- crop: every box in one pass ---------------------------------------------------------------


@nb.njit(**_JIT)
def crop_pass(
    points,
    index,
    R,
    t,
    roi_lo,
    roi_hi,
    box_lo,
    box_hi,
    top_lo,
    top_hi,
    col_lo,
    col_hi,
    x0,
    y0,
    cell,
    nx,
    ny,
    cell_start,
    cell_boxes,
):
    """Classify the scan points ``points[index]`` by template-frame boxes placed by
    T_scan_template = (R, t).

    A point is tested only against the boxes listed for its (x, y) cell of a grid over the ROI
    (``cell_start``/``cell_boxes``: CSR lists of box numbers, in test order, from
    ``box_lists``). Returns (rod, top, collected, removed_per_box, n_roi): indices into
    ``points`` of the points inside the ROI and outside every removal box (the first hit in box
    order counts), of the points inside the top box and the collect box ([col_lo, col_hi], the
    test ``to_frame_in_box_at`` makes), the count each box removed, and the points in the ROI."""
    n = index.shape[0]
    nb_ = box_lo.shape[0]
    rod = np.empty(n, np.int64)
    top = np.empty(n, np.int64)
    col = np.empty(n, np.int64)
    removed = np.zeros(nb_, np.int64)
    nr = 0
    nt = 0
    nc = 0
    cx0, cx1, cy0, cy1, cz0, cz1 = col_lo[0], col_hi[0], col_lo[1], col_hi[1], col_lo[2], col_hi[2]
    n_roi = 0
    inv = 1.0 / cell
    tx0, tx1, ty0, ty1, tz0, tz1 = top_lo[0], top_hi[0], top_lo[1], top_hi[1], top_lo[2], top_hi[2]
    rx0, rx1, ry0, ry1, rz0, rz1 = roi_lo[0], roi_hi[0], roi_lo[1], roi_hi[1], roi_lo[2], roi_hi[2]
    for j in range(n):
        i = index[j]
        dx = points[i, 0] - t[0]
        dy = points[i, 1] - t[1]
        dz = points[i, 2] - t[2]
        x = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        if (x >= tx0) & (x <= tx1) & (y >= ty0) & (y <= ty1) & (z >= tz0) & (z <= tz1):
            top[nt] = i
            nt += 1
        if (x >= cx0) & (x <= cx1) & (y >= cy0) & (y <= cy1) & (z >= cz0) & (z <= cz1):
            col[nc] = i
            nc += 1
        if not ((x >= rx0) & (x <= rx1) & (y >= ry0) & (y <= ry1) & (z >= rz0) & (z <= rz1)):
            continue
        n_roi += 1
        cx = int((x - x0) * inv)  # >= 0 inside the ROI, which the grid starts at
        cy = int((y - y0) * inv)
        c = min(max(cx, 0), nx - 1) * ny + min(max(cy, 0), ny - 1)
        hit = -1
        for e in range(cell_start[c], cell_start[c + 1]):
            b = cell_boxes[e]
            if (
                (x >= box_lo[b, 0])
                & (x <= box_hi[b, 0])
                & (y >= box_lo[b, 1])
                & (y <= box_hi[b, 1])
                & (z >= box_lo[b, 2])
                & (z <= box_hi[b, 2])
            ):
                hit = b
                break
        if hit >= 0:
            removed[hit] += 1
        else:
            rod[nr] = i
            nr += 1
    return rod[:nr].copy(), top[:nt].copy(), col[:nc].copy(), removed, n_roi


def box_lists(
    box_lo: np.ndarray, box_hi: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell: float
) -> tuple[float, float, int, int, np.ndarray, np.ndarray]:
    """A 2D grid over [lo, hi] (x, y) and, per cell, the boxes (numbers, ascending) whose x-y
    extent touches the cell: the lookup ``crop_pass`` uses. Returns (x0, y0, nx, ny, start, boxes)."""
    x0, y0 = float(lo[0]), float(lo[1])
    nx = max(1, int(np.ceil((hi[0] - x0) / cell)))
    ny = max(1, int(np.ceil((hi[1] - y0) / cell)))
    lists: list[list[int]] = [[] for _ in range(nx * ny)]
    for b in range(len(box_lo)):
        ix0 = max(0, int(np.floor((box_lo[b, 0] - x0) / cell)))
        ix1 = min(nx - 1, int(np.floor((box_hi[b, 0] - x0) / cell)))
        iy0 = max(0, int(np.floor((box_lo[b, 1] - y0) / cell)))
        iy1 = min(ny - 1, int(np.floor((box_hi[b, 1] - y0) / cell)))
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                lists[ix * ny + iy].append(b)
    start = np.zeros(nx * ny + 1, np.int64)
    start[1:] = np.cumsum([len(v) for v in lists])
    flat = np.array([b for v in lists for b in v], dtype=np.int64)
    return x0, y0, nx, ny, start, flat


# --- voxel hashing ------------------------------------------------------------------------------


@nb.njit(**_JIT)
def _voxel_ids(points, index, voxel):
    """(M,) voxel id of each point ``points[index[j]]``, ids numbered by first occurrence; and
    the voxel count. Open-addressing hash of the integer voxel coordinates (exact)."""
    n = index.shape[0]
    cap = 1
    while cap < 2 * n + 16:
        cap <<= 1
    mask = cap - 1
    keys = np.empty((cap, 3), np.int64)
    slot_id = np.full(cap, -1, np.int64)
    ids = np.empty(n, np.int64)
    nv = 0
    la = np.int64(-(1 << 62))  # the previous point's voxel: scans come in pixel order, so
    lb = la  # neighbours share voxels and most points skip the table
    lc = la
    lid = -1
    for j in range(n):
        i = index[j]
        a = np.int64(np.floor(points[i, 0] / voxel))
        b = np.int64(np.floor(points[i, 1] / voxel))
        c = np.int64(np.floor(points[i, 2] / voxel))
        if a == la and b == lb and c == lc:
            ids[j] = lid
            continue
        la = a
        lb = b
        lc = c
        hsh = (a * 73856093) ^ (b * 19349663) ^ (c * 83492791)
        s = hsh & mask
        while True:
            v = slot_id[s]
            if v < 0:
                slot_id[s] = nv
                keys[s, 0] = a
                keys[s, 1] = b
                keys[s, 2] = c
                ids[j] = nv
                nv += 1
                break
            if keys[s, 0] == a and keys[s, 1] == b and keys[s, 2] == c:
                ids[j] = v
                break
            s = (s + 1) & mask
        lid = ids[j]
    return ids, nv


@nb.njit(**_JIT)
def _centroids(points, index, ids, nv):
    out = np.zeros((nv, 3))
    cnt = np.zeros(nv, np.int64)
    for j in range(index.shape[0]):
        i = index[j]
        v = ids[j]
        out[v, 0] += points[i, 0]
        out[v, 1] += points[i, 1]
        out[v, 2] += points[i, 2]
        cnt[v] += 1
    for v in range(nv):
        out[v, 0] /= cnt[v]
        out[v, 1] /= cnt[v]
        out[v, 2] /= cnt[v]
    return out


@nb.njit(**_JIT)
def voxel_centroids(points, voxel):
    """Centroid per voxel (voxels in first-occurrence order) and the (N,) voxel of each point."""
    index = np.arange(points.shape[0])
    ids, nv = _voxel_ids(points, index, voxel)
    return _centroids(points, index, ids, nv), ids


@nb.njit(**_JIT)
def voxel_counts(points, voxel):
    """(N,) number of points sharing each point's voxel."""
    index = np.arange(points.shape[0])
    ids, nv = _voxel_ids(points, index, voxel)
    cnt = np.zeros(nv, np.int64)
    for j in range(index.shape[0]):
        cnt[ids[j]] += 1
    out = np.empty(index.shape[0], np.int64)
    for j in range(index.shape[0]):
        out[j] = cnt[ids[j]]
    return out


@nb.njit(**_JIT)
def rod_voxels(points, index, iso_voxel, min_count, voxel):
    """The rod points ``points[index]``: drop those with fewer than ``min_count`` points in their
    ``iso_voxel`` voxel, then the centroid per ``voxel`` voxel (0: the points themselves).
    Returns (centroids, kept index)."""
    ids, nv = _voxel_ids(points, index, iso_voxel)
    cnt = np.zeros(nv, np.int64)
    for j in range(index.shape[0]):
        cnt[ids[j]] += 1
    kept = np.empty(index.shape[0], np.int64)
    m = 0
    for j in range(index.shape[0]):
        if cnt[ids[j]] >= min_count:
            kept[m] = index[j]
            m += 1
    kept = kept[:m].copy()
    if voxel > 0:
        ids2, nv2 = _voxel_ids(points, kept, voxel)
        return _centroids(points, kept, ids2, nv2), kept
    out = np.empty((m, 3))
    for j in range(m):
        out[j, 0] = points[kept[j], 0]
        out[j, 1] = points[kept[j], 1]
        out[j, 2] = points[kept[j], 2]
    return out, kept


# --- k nearest neighbours on a uniform grid ---------------------------------------------------


@nb.njit(**_JIT)
def _grid(points, h):
    n = points.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = points[0, a]
        hi[a] = points[0, a]
    for i in range(n):
        for a in range(3):
            lo[a] = min(lo[a], points[i, a])
            hi[a] = max(hi[a], points[i, a])
    inv = 1.0 / h
    nx = int((hi[0] - lo[0]) * inv) + 1
    ny = int((hi[1] - lo[1]) * inv) + 1
    nz = int((hi[2] - lo[2]) * inv) + 1
    cell = np.empty(n, np.int64)
    for i in range(n):
        cx = min(int((points[i, 0] - lo[0]) * inv), nx - 1)
        cy = min(int((points[i, 1] - lo[1]) * inv), ny - 1)
        cz = min(int((points[i, 2] - lo[2]) * inv), nz - 1)
        cell[i] = (cx * ny + cy) * nz + cz
    ncell = nx * ny * nz
    start = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        start[cell[i] + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        c = cell[i]
        order[fill[c]] = i
        fill[c] += 1
    return lo, nx, ny, nz, start, order


@nb.njit(inline="always", **_JIT)
def _insert(od, oi, cnt, k, dd, q):
    """Keep the k smallest (dd, q) sorted by dd in od/oi (equal dd: the earlier candidate first)."""
    if cnt < k:
        b = cnt - 1
        cnt += 1
    elif dd < od[k - 1]:
        b = k - 2
    else:
        return cnt
    while b >= 0 and od[b] > dd:
        od[b + 1] = od[b]
        oi[b + 1] = oi[b]
        b -= 1
    od[b + 1] = dd
    oi[b + 1] = q
    return cnt


@nb.njit(**_JIT)
def kth_distance_sample(points, k, n_sample, h0):
    """Median k-th neighbour distance of ``n_sample`` evenly spread points (searched within a
    3x3x3 block of cells of size h0): the cell-size heuristic of ``knn_grid``."""
    n = points.shape[0]
    lo, nx, ny, nz, start, order = _grid(points, h0)
    step = max(1, n // n_sample)
    res = np.empty(n_sample)
    od = np.empty(k)
    oi = np.empty(k, np.int64)
    m = 0
    for s in range(0, n, step):
        if m >= n_sample:
            break
        px = points[s, 0]
        py = points[s, 1]
        pz = points[s, 2]
        cx = min(int((px - lo[0]) / h0), nx - 1)
        cy = min(int((py - lo[1]) / h0), ny - 1)
        cz = min(int((pz - lo[2]) / h0), nz - 1)
        cnt = 0
        for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
            for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                base = (ax * ny + ay) * nz
                for tt in range(start[base + max(cz - 1, 0)], start[base + min(cz + 2, nz)]):
                    q = order[tt]
                    dx = points[q, 0] - px
                    dy = points[q, 1] - py
                    dz = points[q, 2] - pz
                    cnt = _insert(od, oi, cnt, k, dx * dx + dy * dy + dz * dz, q)
        if cnt == k:
            res[m] = np.sqrt(od[k - 1])
            m += 1
    return np.median(res[:m]) if m > 0 else h0


@nb.njit(**_JIT)
def _block_radius(px, py, pz, cx, cy, cz, R, lo, h, nx, ny, nz, big):
    """The radius around (px, py, pz) that the (2R+1)^3 block of cells around its cell (cx, cy, cz)
    covers completely (a side at the grid's edge is complete: nothing lies beyond it); ``big``
    when every side is at the edge."""
    g = big
    if cx - R > 0:
        g = min(g, px - (lo[0] + (cx - R) * h))
    if cx + R + 1 < nx:
        g = min(g, lo[0] + (cx + R + 1) * h - px)
    if cy - R > 0:
        g = min(g, py - (lo[1] + (cy - R) * h))
    if cy + R + 1 < ny:
        g = min(g, lo[1] + (cy + R + 1) * h - py)
    if cz - R > 0:
        g = min(g, pz - (lo[2] + (cz - R) * h))
    if cz + R + 1 < nz:
        g = min(g, lo[2] + (cz + R + 1) * h - pz)
    return g


@nb.njit(**_JIT)
def knn_grid(points, k, h):
    """(N, k) int32 indices of each point's k nearest neighbours, sorted by distance, exact.

    A uniform grid of cell size h. The points of one cell share the candidates of its 3x3x3
    block (their coordinates gathered into contiguous arrays). A query keeps the candidates
    within 1.5x (squared) the previous query's k-th distance (all of them when too few), sorts
    those by a counting sort into 64 distance buckets and an insertion pass (nearly sorted:
    cheap, few mispredicted branches), then, while the k-th distance exceeds the radius the
    searched block guarantees, adds the shell of the next larger block."""
    n = points.shape[0]
    lo, nx, ny, nz, start, order = _grid(points, h)
    out = np.empty((n, k), np.int32)
    cap = 512
    cand = np.empty(cap, np.int64)
    cxs = np.empty(cap)
    cys = np.empty(cap)
    czs = np.empty(cap)
    d = np.empty(cap)
    sd = np.empty(cap)
    si = np.empty(cap, np.int64)
    bk = np.empty(cap, np.int64)
    od = np.empty(cap)
    oi = np.empty(cap, np.int64)
    NB = 64
    cntb = np.zeros(NB + 1, np.int64)
    ncell = nx * ny * nz
    big = 1e300
    tau = -1.0
    for c in range(ncell):
        s0 = start[c]
        s1 = start[c + 1]
        if s1 == s0:
            continue
        cz = c % nz
        cy = (c // nz) % ny
        cx = c // (ny * nz)
        m = 0
        for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
            for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                base = (ax * ny + ay) * nz
                m += start[base + min(cz + 2, nz)] - start[base + max(cz - 1, 0)]
        if max(m, k) > cap:
            cap = 2 * max(m, k)
            cand = np.empty(cap, np.int64)
            cxs = np.empty(cap)
            cys = np.empty(cap)
            czs = np.empty(cap)
            d = np.empty(cap)
            sd = np.empty(cap)
            si = np.empty(cap, np.int64)
            bk = np.empty(cap, np.int64)
            od = np.empty(cap)
            oi = np.empty(cap, np.int64)
        m = 0
        for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
            for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                base = (ax * ny + ay) * nz
                for tt in range(start[base + max(cz - 1, 0)], start[base + min(cz + 2, nz)]):
                    q = order[tt]
                    cand[m] = q
                    cxs[m] = points[q, 0]
                    cys[m] = points[q, 1]
                    czs[m] = points[q, 2]
                    m += 1
        for t in range(s0, s1):
            i = order[t]
            px = points[i, 0]
            py = points[i, 1]
            pz = points[i, 2]
            for j in range(m):
                dx = cxs[j] - px
                dy = cys[j] - py
                dz = czs[j] - pz
                d[j] = dx * dx + dy * dy + dz * dz
            cnt = 0
            th = 1.5 * tau
            if tau > 0.0:
                for j in range(m):
                    if d[j] <= th:
                        sd[cnt] = d[j]
                        si[cnt] = cand[j]
                        cnt += 1
            if cnt < k:
                th = 0.0
                for j in range(m):
                    sd[j] = d[j]
                    si[j] = cand[j]
                    th = max(th, d[j])
                cnt = m
            # Sort sd[:cnt] into od/oi: counting sort by bucket, then an insertion pass.
            scale = NB / (th * 1.000001 + 1e-300)
            for b in range(NB + 1):
                cntb[b] = 0
            for j in range(cnt):
                b = min(int(sd[j] * scale), NB - 1)
                bk[j] = b
                cntb[b + 1] += 1
            for b in range(NB):
                cntb[b + 1] += cntb[b]
            for j in range(cnt):
                b = bk[j]
                pos = cntb[b]
                cntb[b] = pos + 1
                od[pos] = sd[j]
                oi[pos] = si[j]
            for a in range(1, cnt):
                vd = od[a]
                vi = oi[a]
                b = a - 1
                while b >= 0 and od[b] > vd:
                    od[b + 1] = od[b]
                    oi[b + 1] = oi[b]
                    b -= 1
                od[b + 1] = vd
                oi[b + 1] = vi
            kk = min(k, cnt)
            R = 1
            while True:
                g = _block_radius(px, py, pz, cx, cy, cz, R, lo, h, nx, ny, nz, big)
                if (kk == k and od[k - 1] <= g * g) or g >= big:
                    break
                R += 1  # add the shell of the next block into the sorted k-buffer od/oi
                for ax in range(max(cx - R, 0), min(cx + R + 1, nx)):
                    for ay in range(max(cy - R, 0), min(cy + R + 1, ny)):
                        base = (ax * ny + ay) * nz
                        side = abs(ax - cx) == R or abs(ay - cy) == R
                        for az in range(max(cz - R, 0), min(cz + R + 1, nz)):
                            if not side and abs(az - cz) != R:
                                continue
                            for tt in range(start[base + az], start[base + az + 1]):
                                q = order[tt]
                                dx = points[q, 0] - px
                                dy = points[q, 1] - py
                                dz = points[q, 2] - pz
                                dd = dx * dx + dy * dy + dz * dz
                                if kk < k:
                                    b = kk - 1
                                    kk += 1
                                elif dd < od[k - 1]:
                                    b = k - 2
                                else:
                                    continue
                                while b >= 0 and od[b] > dd:
                                    od[b + 1] = od[b]
                                    oi[b + 1] = oi[b]
                                    b -= 1
                                od[b + 1] = dd
                                oi[b + 1] = q
            tau = od[kk - 1]
            for r in range(k):
                out[i, r] = oi[min(r, kk - 1)]
    return out


@nb.njit(**_JIT)
def knn_at(points, qidx, k, h):
    """(M, k) int64 indices of the k nearest points of each ``points[qidx[j]]`` (itself included),
    sorted by distance, exact (the set and order ``cKDTree.query`` gives; equal distances: the
    one met first). For few queries with a large k (no per-point lists of every point).

    A uniform grid of cell size h (about the k-th neighbour distance): the candidates of the
    query's 3x3x3 block, counted into 64 distance buckets; the bucket holding the k-th smallest
    is sorted to find it; when it exceeds the radius the block guarantees, the next larger
    block. The k are then the lower buckets' candidates (a stable counting sort) and the first
    of that bucket, ordered by a final insertion pass (stable: equal distances keep their order)."""
    lo, nx, ny, nz, start, order = _grid(points, h)
    m = qidx.shape[0]
    out = np.empty((m, k), np.int64)
    cap = 1024
    d = np.empty(cap)
    ci = np.empty(cap, np.int64)
    bk = np.empty(cap, np.int64)
    NB = 64
    cntb = np.zeros(NB + 1, np.int64)
    od = np.empty(k)
    oi = np.empty(k, np.int64)
    sd = np.empty(cap)
    si = np.empty(cap, np.int64)
    big = 1e300
    inv = 1.0 / h
    for j in range(m):
        i = qidx[j]
        px = points[i, 0]
        py = points[i, 1]
        pz = points[i, 2]
        cx = min(int((px - lo[0]) * inv), nx - 1)
        cy = min(int((py - lo[1]) * inv), ny - 1)
        cz = min(int((pz - lo[2]) * inv), nz - 1)
        R = 1
        while True:
            cnt = 0
            dmax = 0.0
            for ax in range(max(cx - R, 0), min(cx + R + 1, nx)):
                for ay in range(max(cy - R, 0), min(cy + R + 1, ny)):
                    base = (ax * ny + ay) * nz
                    t0 = start[base + max(cz - R, 0)]
                    t1 = start[base + min(cz + R + 1, nz)]
                    if cnt + (t1 - t0) > cap:
                        cap = 2 * (cnt + (t1 - t0))
                        d2 = np.empty(cap)
                        d2[:cnt] = d[:cnt]
                        d = d2
                        c2 = np.empty(cap, np.int64)
                        c2[:cnt] = ci[:cnt]
                        ci = c2
                        bk = np.empty(cap, np.int64)
                        sd = np.empty(cap)
                        si = np.empty(cap, np.int64)
                    for tt in range(t0, t1):
                        q = order[tt]
                        dx = points[q, 0] - px
                        dy = points[q, 1] - py
                        dz = points[q, 2] - pz
                        dd = dx * dx + dy * dy + dz * dz
                        d[cnt] = dd
                        ci[cnt] = q
                        dmax = max(dmax, dd)
                        cnt += 1
            g = _block_radius(px, py, pz, cx, cy, cz, R, lo, h, nx, ny, nz, big)
            if cnt < k:
                if g >= big:  # fewer than k points in the whole grid: k <= n is the caller's
                    for r in range(k):
                        out[j, r] = -1
                    break
                R += 1
                continue
            # distance buckets (monotone in the distance): the one the k-th smallest falls in
            scale = NB / (dmax * 1.000001 + 1e-300)
            for b in range(NB + 1):
                cntb[b] = 0
            for t in range(cnt):
                b = min(int(d[t] * scale), NB - 1)
                bk[t] = b
                cntb[b + 1] += 1
            for b in range(NB):
                cntb[b + 1] += cntb[b]
            B = 0
            while cntb[B + 1] < k:
                B += 1
            below = cntb[B]  # candidates in the buckets below B: all among the k
            # bucket B's candidates in order, sorted stably: the k-th is its (k - below)-th
            nbb = 0
            for t in range(cnt):
                if bk[t] == B:
                    vd = d[t]
                    vi = ci[t]
                    a = nbb - 1
                    while a >= 0 and sd[a] > vd:
                        sd[a + 1] = sd[a]
                        si[a + 1] = si[a]
                        a -= 1
                    sd[a + 1] = vd
                    si[a + 1] = vi
                    nbb += 1
            kth = sd[k - below - 1]
            if not (kth <= g * g or g >= big):
                R += 1
                continue
            # the lower buckets by a stable counting sort, then bucket B's first, one insertion pass
            for b in range(B + 1):
                cntb[b] = 0
            for t in range(cnt):
                if bk[t] < B:
                    cntb[bk[t] + 1] += 1
            for b in range(B):
                cntb[b + 1] += cntb[b]
            for t in range(cnt):
                b = bk[t]
                if b < B:
                    pos = cntb[b]
                    cntb[b] = pos + 1
                    od[pos] = d[t]
                    oi[pos] = ci[t]
            for r in range(k - below):
                od[below + r] = sd[r]
                oi[below + r] = si[r]
            for a in range(1, below):
                vd = od[a]
                vi = oi[a]
                b = a - 1
                while b >= 0 and od[b] > vd:
                    od[b + 1] = od[b]
                    oi[b + 1] = oi[b]
                    b -= 1
                od[b + 1] = vd
                oi[b + 1] = vi
            for r in range(k):
                out[j, r] = oi[r]
            break
    return out


@nb.njit(**_JIT)
def nearest_within(points_q, tree_points, h, max_dist):
    """(M,) distance and index of each query's nearest ``tree_points`` point within ``max_dist``
    (inf and -1 beyond): a grid of cell size h >= max_dist, 3x3x3 cells."""
    lo, nx, ny, nz, start, order = _grid(tree_points, h)
    inv = 1.0 / h
    m = points_q.shape[0]
    dist = np.full(m, np.inf)
    idx = np.full(m, -1, np.int64)
    md2 = max_dist * max_dist
    for i in range(m):
        px = points_q[i, 0]
        py = points_q[i, 1]
        pz = points_q[i, 2]
        cx = int(np.floor((px - lo[0]) * inv))
        cy = int(np.floor((py - lo[1]) * inv))
        cz = int(np.floor((pz - lo[2]) * inv))
        best = md2
        bi = -1
        for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
            for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                base = (ax * ny + ay) * nz
                z0 = max(cz - 1, 0)
                z1 = min(cz + 2, nz)
                if z1 <= z0:
                    continue
                for tt in range(start[base + z0], start[base + z1]):
                    q = order[tt]
                    dx = tree_points[q, 0] - px
                    dy = tree_points[q, 1] - py
                    dz = tree_points[q, 2] - pz
                    dd = dx * dx + dy * dy + dz * dz
                    if dd <= best and (dd < best or bi < 0 or q < bi):
                        best = dd
                        bi = q
        if bi >= 0:
            dist[i] = np.sqrt(best)
            idx[i] = bi
    return dist, idx


@nb.njit(**_JIT)
def count_within(points_q, tree_points, r):
    """How many queries have a ``tree_points`` point at a distance strictly below ``r`` (the
    finite answers of ``cKDTree(tree_points).query(points_q, distance_upper_bound=r)``, which
    compares squared distances with r**2): a grid of cell size r, 3x3x3 cells, no tree."""
    lo, nx, ny, nz, start, order = _grid(tree_points, r)
    inv = 1.0 / r
    r2 = r * r
    hits = 0
    for i in range(points_q.shape[0]):
        px = points_q[i, 0]
        py = points_q[i, 1]
        pz = points_q[i, 2]
        cx = int(np.floor((px - lo[0]) * inv))
        cy = int(np.floor((py - lo[1]) * inv))
        cz = int(np.floor((pz - lo[2]) * inv))
        found = False
        for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
            for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                base = (ax * ny + ay) * nz
                z0 = max(cz - 1, 0)
                z1 = min(cz + 2, nz)
                if z1 <= z0:
                    continue
                for tt in range(start[base + z0], start[base + z1]):
                    q = order[tt]
                    dx = tree_points[q, 0] - px
                    dy = tree_points[q, 1] - py
                    dz = tree_points[q, 2] - pz
                    if dx * dx + dy * dy + dz * dz < r2:
                        found = True
                        break
                if found:
                    break
            if found:
                break
        if found:
            hits += 1
    return hits


# --- normals: covariance and the closed-form 3x3 eigen solve, per point -------------------


@nb.njit(**_JIT)
def _eig_sym3(a, b, c, d, e, f):
    """Eigenvalues (descending) and the unit eigenvector of the smallest of [[a d e][d b f][e f c]]
    (the same closed form as ``normals.smallest_eigvec_sym3``)."""
    q = (a + b + c) / 3.0
    p1 = d * d + e * e + f * f
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    if not p > 1e-300:
        return q, q, q, 0.0, 0.0, 1.0
    # Smallest eigenvalue by Newton on the characteristic cubic from below (monotone for a
    # positive semi-definite matrix: the cubic is concave left of its inflection); the
    # trigonometric closed form when it does not settle fast (a near-double smallest root).
    c1 = a + b + c
    c2 = a * b + a * c + b * c - p1
    c3 = a * b * c + 2.0 * d * e * f - a * f * f - b * e * e - c * d * d
    lam = c3 / c2 if c2 > 1e-300 else 0.0  # left of the root: g(c3 / c2) <= 0
    done = False
    for _ in range(12):
        g = ((lam - c1) * lam + c2) * lam - c3
        dg = (3.0 * lam - 2.0 * c1) * lam + c2
        if not dg > 0.0:
            break
        step = g / dg
        lam -= step
        if abs(step) <= 1e-13 * c1:
            done = True
            break
    if done and lam <= q:
        l3 = lam
        s_ = c1 - l3
        disc = max(s_ * s_ - 4.0 * (c2 - l3 * s_), 0.0)
        l1 = 0.5 * (s_ + np.sqrt(disc))
        l2 = s_ - l1
        return _eig_vector(a, b, c, d, e, f, l1, l2, l3)
    ip = 1.0 / p
    ba = (a - q) * ip
    bb = (b - q) * ip
    bc = (c - q) * ip
    bd = d * ip
    be = e * ip
    bf = f * ip
    det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be)
    r = min(max(det / 2.0, -1.0), 1.0)
    cphi = np.cos(np.arccos(r) / 3.0)  # phi in [0, pi/3]
    sphi = np.sqrt(max(1.0 - cphi * cphi, 0.0))
    l1 = q + 2.0 * p * cphi
    l3 = q - p * (cphi + 1.7320508075688772 * sphi)  # q + 2 p cos(phi + 2 pi / 3)
    l2 = 3.0 * q - l1 - l3
    return _eig_vector(a, b, c, d, e, f, l1, l2, l3)


@nb.njit(**_JIT)
def _eig_vector(a, b, c, d, e, f, l1, l2, l3):
    """(l1, l2, l3, unit eigenvector of l3) of [[a d e][d b f][e f c]]."""
    # rows of A - l3 I; the eigenvector is the largest cross product of two rows
    r0x, r0y, r0z = a - l3, d, e
    r1x, r1y, r1z = d, b - l3, f
    r2x, r2y, r2z = e, f, c - l3
    c01x, c01y, c01z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c02x, c02y, c02z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c12x, c12y, c12z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    n01 = c01x * c01x + c01y * c01y + c01z * c01z
    n02 = c02x * c02x + c02y * c02y + c02z * c02z
    n12 = c12x * c12x + c12y * c12y + c12z * c12z
    if n01 >= n02:
        if n01 >= n12:
            vx, vy, vz, nn = c01x, c01y, c01z, n01
        else:
            vx, vy, vz, nn = c12x, c12y, c12z, n12
    elif n02 >= n12:
        vx, vy, vz, nn = c02x, c02y, c02z, n02
    else:
        vx, vy, vz, nn = c12x, c12y, c12z, n12
    norm = np.sqrt(max(nn, 1e-300))
    if norm < 1e-150:
        return l1, l2, l3, 0.0, 0.0, 1.0
    return l1, l2, l3, vx / norm, vy / norm, vz / norm


@nb.njit(**_JIT)
def pca_normals(points, neighbors, k):
    """(N, 3) unit normals (PCA sign) and (N, 3) eigenvalues (descending) from the first k
    neighbours of each point: the covariance of the neighbourhood (divided by k), accumulated
    in one pass relative to the point itself (no cancellation: neighbourhoods are small)."""
    n = points.shape[0]
    normals = np.empty((n, 3))
    eig = np.empty((n, 3))
    for i in range(n):
        px = points[i, 0]
        py = points[i, 1]
        pz = points[i, 2]
        sx = 0.0
        sy = 0.0
        sz = 0.0
        sxx = 0.0
        syy = 0.0
        szz = 0.0
        sxy = 0.0
        sxz = 0.0
        syz = 0.0
        for j in range(k):
            q = neighbors[i, j]
            x = points[q, 0] - px
            y = points[q, 1] - py
            z = points[q, 2] - pz
            sx += x
            sy += y
            sz += z
            sxx += x * x
            syy += y * y
            szz += z * z
            sxy += x * y
            sxz += x * z
            syz += y * z
        mx = sx / k
        my = sy / k
        mz = sz / k
        l1, l2, l3, vx, vy, vz = _eig_sym3(
            sxx / k - mx * mx,
            syy / k - my * my,
            szz / k - mz * mz,
            sxy / k - mx * my,
            sxz / k - mx * mz,
            syz / k - my * mz,
        )
        normals[i, 0] = vx
        normals[i, 1] = vy
        normals[i, 2] = vz
        eig[i, 0] = l1
        eig[i, 1] = l2
        eig[i, 2] = l3
    return normals, eig


@nb.njit(**_JIT)
def sign_consistency(normals, neighbors, k, step):
    """Fraction of (point, neighbour j < k) pairs, over every ``step``-th point, whose normals
    have a positive dot product."""
    agree = 0
    total = 0
    for i in range(0, normals.shape[0], step):
        for j in range(1, k):
            q = neighbors[i, j]
            if normals[i, 0] * normals[q, 0] + normals[i, 1] * normals[q, 1] + normals[i, 2] * normals[q, 2] > 0.0:
                agree += 1
            total += 1
    return agree / max(total, 1)


@nb.njit(**_JIT)
def orient_to_viewpoint(raw, points, view):
    """``raw`` normals flipped where they face away from the point ``view``: (normals, flipped)."""
    n = raw.shape[0]
    out = np.empty((n, 3))
    flip = np.empty(n, np.bool_)
    for i in range(n):
        f = (
            raw[i, 0] * (view[0] - points[i, 0])
            + raw[i, 1] * (view[1] - points[i, 1])
            + raw[i, 2] * (view[2] - points[i, 2])
        )
        fl = f < 0.0
        flip[i] = fl
        sgn = -1.0 if fl else 1.0
        out[i, 0] = sgn * raw[i, 0]
        out[i, 1] = sgn * raw[i, 1]
        out[i, 2] = sgn * raw[i, 2]
    return out, flip


# --- centerline: mean of the neighbours' shifted points ------------------------------------


@nb.njit(**_JIT)
def refine_centerline(points, normals, neighbors, k, radius, iterations):
    """Shift along -normal by ``radius``; then ``iterations`` times replace each normal by the
    unit direction from the mean of its first k neighbours' shifted points to the point, and
    re-shift. Returns (shifted (N, 3), refined normals (N, 3))."""
    n = points.shape[0]
    nrm = normals.copy()
    sh = np.empty((n, 3))
    for i in range(n):
        for a in range(3):
            sh[i, a] = points[i, a] - radius * nrm[i, a]
    new = np.empty((n, 3))
    for _ in range(iterations):
        for i in range(n):
            ax = 0.0
            ay = 0.0
            az = 0.0
            for j in range(k):
                q = neighbors[i, j]
                ax += sh[q, 0]
                ay += sh[q, 1]
                az += sh[q, 2]
            vx = points[i, 0] - ax / k
            vy = points[i, 1] - ay / k
            vz = points[i, 2] - az / k
            ln = np.sqrt(vx * vx + vy * vy + vz * vz)
            if ln > 1e-9:
                new[i, 0] = vx / ln
                new[i, 1] = vy / ln
                new[i, 2] = vz / ln
            else:
                new[i, 0] = nrm[i, 0]
                new[i, 1] = nrm[i, 1]
                new[i, 2] = nrm[i, 2]
        for i in range(n):
            for a in range(3):
                nrm[i, a] = new[i, a]
                sh[i, a] = points[i, a] - radius * nrm[i, a]
    return sh, nrm


# --- MSAC: score many plane hypotheses -----------------------------------------------------


@nb.njit(**_JIT)
def msac_best(points, tri, t2):
    """Best plane (normal, d, cost) among the 3-point hypotheses ``tri`` (M, 3) by the MSAC cost
    sum(min(r^2, t2)). Degenerate triples are skipped; ties keep the earlier hypothesis."""
    best_cost = np.inf
    bn = np.array([0.0, 0.0, 1.0])
    bd = 0.0
    n = points.shape[0]
    for h in range(tri.shape[0]):
        a = tri[h, 0]
        b = tri[h, 1]
        c = tri[h, 2]
        ux = points[b, 0] - points[a, 0]
        uy = points[b, 1] - points[a, 1]
        uz = points[b, 2] - points[a, 2]
        vx = points[c, 0] - points[a, 0]
        vy = points[c, 1] - points[a, 1]
        vz = points[c, 2] - points[a, 2]
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        ln = np.sqrt(nx * nx + ny * ny + nz * nz)
        if not ln > 1e-9:
            continue
        nx /= ln
        ny /= ln
        nz /= ln
        d = -(nx * points[a, 0] + ny * points[a, 1] + nz * points[a, 2])
        cost = 0.0
        for i in range(n):
            r = points[i, 0] * nx + points[i, 1] * ny + points[i, 2] * nz + d
            r2 = r * r
            cost += r2 if r2 < t2 else t2
            if cost >= best_cost:
                break
        if cost < best_cost:
            best_cost = cost
            bn[0] = nx
            bn[1] = ny
            bn[2] = nz
            bd = d
    return bn, bd, best_cost


# --- registration helpers -------------------------------------------------------------------


@nb.njit(**_JIT)
def to_frame_in_box(points, R, t, lo, hi, stride=1):
    """Every ``stride``-th point expressed in the frame of T_scan_frame = (R, t),
    ``p_f = R^T (p - t)``, keeping those inside the frame's box [lo, hi]."""
    n = points.shape[0]
    out = np.empty((n // stride + 1, 3))
    m = 0
    for i in range(0, n, stride):
        dx = points[i, 0] - t[0]
        dy = points[i, 1] - t[1]
        dz = points[i, 2] - t[2]
        x = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        if x < lo[0] or x > hi[0]:
            continue
        y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        if y < lo[1] or y > hi[1]:
            continue
        z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        if z < lo[2] or z > hi[2]:
            continue
        out[m, 0] = x
        out[m, 1] = y
        out[m, 2] = z
        m += 1
    return out[:m]


@nb.njit(**_JIT)
def to_frame_in_box_at(points, index, R, t, lo, hi):
    """``to_frame_in_box(points[index], R, t, lo, hi)`` without gathering ``points[index]``."""
    n = index.shape[0]
    out = np.empty((n, 3))
    m = 0
    for j in range(n):
        i = index[j]
        dx = points[i, 0] - t[0]
        dy = points[i, 1] - t[1]
        dz = points[i, 2] - t[2]
        x = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        if x < lo[0] or x > hi[0]:
            continue
        y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        if y < lo[1] or y > hi[1]:
            continue
        z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        if z < lo[2] or z > hi[2]:
            continue
        out[m, 0] = x
        out[m, 1] = y
        out[m, 2] = z
        m += 1
    return out[:m]


@nb.njit(**_JIT)
def outline_scores(points2, segs, yaws_rad, tol):
    """For each yaw, how many 2D points (rotated by -yaw) lie within ``tol`` of any segment
    ``segs[e] = (ax, ay, bx, by)``."""
    ny = yaws_rad.shape[0]
    ne = segs.shape[0]
    out = np.zeros(ny, np.int64)
    t2 = tol * tol
    for a in range(ny):
        c = np.cos(yaws_rad[a])
        s = np.sin(yaws_rad[a])
        cnt = 0
        for i in range(points2.shape[0]):
            x = c * points2[i, 0] + s * points2[i, 1]
            y = -s * points2[i, 0] + c * points2[i, 1]
            for e in range(ne):
                ax = segs[e, 0]
                ay = segs[e, 1]
                ux = segs[e, 2] - ax
                uy = segs[e, 3] - ay
                L2 = ux * ux + uy * uy
                tt = ((x - ax) * ux + (y - ay) * uy) / L2
                tt = min(max(tt, 0.0), 1.0)
                dx = x - ax - tt * ux
                dy = y - ay - tt * uy
                if dx * dx + dy * dy <= t2:
                    cnt += 1
                    break
        out[a] = cnt
    return out


@nb.njit(**_JIT)
def cylinder_select(points, R, t, cx, cy, r_lo, r_hi, z_lo, z_hi, stride):
    """Every ``stride``-th point (in the frame of T_scan_frame = (R, t)) with r_lo <= |xy - c| < r_hi
    and z_lo <= z <= z_hi, in that frame."""
    n = points.shape[0]
    out = np.empty((n // stride + 1, 3))
    m = 0
    lo2 = r_lo * r_lo
    hi2 = r_hi * r_hi
    for i in range(0, n, stride):
        dx = points[i, 0] - t[0]
        dy = points[i, 1] - t[1]
        dz = points[i, 2] - t[2]
        z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        if z < z_lo or z > z_hi:
            continue
        x = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        d2 = (x - cx) * (x - cx) + (y - cy) * (y - cy)
        if d2 < lo2 or d2 >= hi2:
            continue
        out[m, 0] = x
        out[m, 1] = y
        out[m, 2] = z
        m += 1
    return out[:m]


@nb.njit(**_JIT)
def plate_grid(points, R, t, x0, y0, cell, nx, ny, band, high):
    """Height classes on a grid in the plate frame of T_scan_plate = (R, t): per cell, whether
    it holds a plate-top point (|z| < band) and a high point (z > high); the plate-top points'
    (x, y) and cell (ix * ny + iy)."""
    n = points.shape[0]
    inv = 1.0 / cell
    g_plate = np.zeros(nx * ny, np.uint8)
    g_high = np.zeros(nx * ny, np.uint8)
    xy = np.empty((n, 2))
    cells = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        dx = points[i, 0] - t[0]
        dy = points[i, 1] - t[1]
        dz = points[i, 2] - t[2]
        x = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        ix = int(np.floor((x - x0) * inv))
        if ix < 0 or ix >= nx:
            continue
        y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        iy = int(np.floor((y - y0) * inv))
        if iy < 0 or iy >= ny:
            continue
        z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        c = ix * ny + iy
        if abs(z) < band:
            g_plate[c] = 1
            xy[m, 0] = x
            xy[m, 1] = y
            cells[m] = c
            m += 1
        elif z > high:
            g_high[c] = 1
    return g_plate, g_high, xy[:m], cells[:m]


@nb.njit(**_JIT)
def pixel_lines(index, pixel_index, width, step):
    """The entries of ``index`` whose pixel (``pixel_index[index[j]]``) lies on a row or a column
    that is a multiple of ``step``: a lattice of full-resolution lines. Straight edges keep
    their full-resolution position (a regular stride would quantise edges nearly parallel to
    the pixel grid to its coarser spacing)."""
    out = np.empty(index.shape[0], np.int64)
    m = 0
    row_start = -1
    row_end = -1
    row_ok = False
    for j in range(index.shape[0]):
        p = pixel_index[index[j]]
        if p < row_start or p >= row_end:
            r = p // width
            row_start = r * width
            row_end = row_start + width
            row_ok = r % step == 0
        if row_ok or (p - row_start) % step == 0:
            out[m] = index[j]
            m += 1
    return out[:m]


@nb.njit(**_JIT)
def lattice_points(points, index, pixel_index, width, step):
    """``points[pixel_lines(index, pixel_index, width, step)]`` in one pass."""
    out = np.empty((index.shape[0], 3))
    m = 0
    row_start = -1
    row_end = -1
    row_ok = False
    for j in range(index.shape[0]):
        i = index[j]
        p = pixel_index[i]
        if p < row_start or p >= row_end:
            r = p // width
            row_start = r * width
            row_end = row_start + width
            row_ok = r % step == 0
        if row_ok or (p - row_start) % step == 0:
            out[m, 0] = points[i, 0]
            out[m, 1] = points[i, 1]
            out[m, 2] = points[i, 2]
            m += 1
    return out[:m]


# --- descriptors: circle fits of the bar's cross-sections --------------------------------------


@nb.njit(**_JIT)
def _solve3(a, b):
    """x of a (3, 3) x = b (3,), Gaussian elimination with partial pivoting (as LAPACK's gesv)."""
    m = a.copy()
    x = b.copy()
    for c in range(3):
        piv = c
        for r in range(c + 1, 3):
            if abs(m[r, c]) > abs(m[piv, c]):
                piv = r
        if piv != c:
            for k in range(3):
                m[c, k], m[piv, k] = m[piv, k], m[c, k]
            x[c], x[piv] = x[piv], x[c]
        for r in range(c + 1, 3):
            f = m[r, c] / m[c, c]
            for k in range(c, 3):
                m[r, k] -= f * m[c, k]
            x[r] -= f * x[c]
    for c in range(2, -1, -1):
        acc = x[c]
        for k in range(c + 1, 3):
            acc -= m[c, k] * x[k]
        x[c] = acc / m[c, c]
    return x


@nb.njit(**_JIT)
def circle_fits(u, v, iters):
    """Radius of a circle fitted to each row of 2D points ``(u[i], v[i])``: the algebraic fit
    (Kasa), then ``iters`` Gauss-Newton steps on the geometric distance. (m, k) -> (m,) radii
    (NaN where a system is singular). Reference: the numpy code of
    ``descriptors._circle_fits_numpy``."""
    m, k = u.shape
    out = np.empty(m)
    A = np.empty((3, 3))
    g = np.empty(3)
    for i in range(m):
        A[:, :] = 0.0
        g[:] = 0.0
        for j in range(k):
            a0, a1 = u[i, j], v[i, j]
            bj = -(a0 * a0 + a1 * a1)
            A[0, 0] += a0 * a0
            A[0, 1] += a0 * a1
            A[0, 2] += a0
            A[1, 1] += a1 * a1
            A[1, 2] += a1
            A[2, 2] += 1.0
            g[0] += a0 * bj
            g[1] += a1 * bj
            g[2] += bj
        A[1, 0], A[2, 0], A[2, 1] = A[0, 1], A[0, 2], A[1, 2]
        for c in range(3):
            A[c, c] += 1e-12
        sol = _solve3(A, g)
        cx, cy = -sol[0] / 2.0, -sol[1] / 2.0
        r = np.sqrt(max(cx * cx + cy * cy - sol[2], 0.0))
        for _ in range(iters):
            A[:, :] = 0.0
            g[:] = 0.0
            for j in range(k):
                du, dv = u[i, j] - cx, v[i, j] - cy
                d = np.sqrt(du * du + dv * dv) + 1e-12
                j0, j1 = -du / d, -dv / d
                res = d - r
                A[0, 0] += j0 * j0
                A[0, 1] += j0 * j1
                A[0, 2] -= j0
                A[1, 1] += j1 * j1
                A[1, 2] -= j1
                A[2, 2] += 1.0
                g[0] -= j0 * res
                g[1] -= j1 * res
                g[2] += res
            A[1, 0], A[2, 0], A[2, 1] = A[0, 1], A[0, 2], A[1, 2]
            for c in range(3):
                A[c, c] += 1e-9
            step = _solve3(A, g)
            cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        out[i] = r
    return out


def warm_up() -> None:
    """Compile (or load from the on-disk cache) every kernel on tiny inputs."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(64, 3))
    R, t = np.eye(3), np.zeros(3)
    lo, hi = -np.ones(3), np.ones(3)
    idx = roi_indices(p, R, t, lo, hi, lo, hi, True)
    x0, y0, nx, ny, cs, cb = box_lists(lo[None] * 0.5, hi[None] * 0.5, lo * 2, hi * 2, 1.0)
    crop_pass(p, idx, R, t, lo * 2, hi * 2, lo[None] * 0.5, hi[None] * 0.5, lo, hi, lo, hi, x0, y0, 1.0, nx, ny, cs, cb)
    take_rows(p, idx)
    voxel_centroids(p, 0.5)
    voxel_counts(p, 0.5)
    rod_voxels(p, idx, 1.5, 2, 0.5)
    rod_voxels(p, idx, 1.5, 2, 0.0)
    kth_distance_sample(p, 4, 8, 1.0)
    nbrs = knn_grid(p, 8, 1.0)
    nearest_within(p, p, 1.0, 0.5)
    knn_at(p, idx[:4], 8, 1.0)
    count_within(p[:4], p, 0.5)
    nr, _ = pca_normals(p, nbrs, 8)
    orient_to_viewpoint(nr, p, np.zeros(3))
    sign_consistency(nr, nbrs, 8, 2)
    refine_centerline(p, p / np.linalg.norm(p, axis=1, keepdims=True), nbrs, 8, 1.0, 1)
    msac_best(p, np.array([[0, 1, 2]], np.int64), 0.01)
    to_frame_in_box(p, R, t, lo, hi, 1)
    to_frame_in_box_at(p, np.arange(64, dtype=np.int64), R, t, lo, hi)
    roi_flying_pixels(
        p,
        np.arange(64, dtype=np.int64),
        8,
        8,
        R,
        t,
        lo,
        hi,
        lo,
        hi,
        True,
        1.0,
        3,
        2,
        np.empty(100, np.float32),
        np.empty(64, np.int32),
        np.empty(64, np.int32),
    )
    outline_scores(p[:, :2].copy(), np.array([[0.0, 0.0, 1.0, 0.0]]), np.zeros(2), 0.5)
    cylinder_select(p, R, t, 0.0, 0.0, 0.0, 1.0, -1.0, 1.0, 1)
    plate_grid(p, R, t, -2.0, -2.0, 0.5, 8, 8, 0.5, 1.0)
    pixel_lines(idx, np.arange(64, dtype=np.int64), 8, 2)
    lattice_points(p, idx, np.arange(64, dtype=np.int64), 8, 2)
    circle_fits(p[:4, :2].T.copy(), p[:4, 1:].T.copy(), 1)
