"""Surfaces of unorganised clouds, and the voxel sampling shared by every SEM method.

Shared part: triangles are sampled on a lattice of spacing ``s`` (default rho / 2, so every
rho-voxel a surface crosses gets a sample) and the samples' voxel keys go straight into a
hash set, never materialising the samples; the result is one point per occupied voxel,
snapped to the voxel centre (the same grid as ``geometry.voxel_downsample``: voxel
``floor(p / rho)``, origin 0).

Unorganised clouds (depth fragments, objects, merged maps), two methods:

* ``mls`` — moving-least-squares projection, numpy/numba only (see ``mls_equalize``).
* ``poisson`` — screened Poisson reconstruction through open3d-cpu (optional extra), its
  mesh trimmed to triangles whose vertices lie within ``trim_rho * rho`` of a raw point,
  sampled as above (see ``poisson_equalize``).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from umereg.errors import InputError

BITS = 21
LIM = 1 << BITS


# --------------------------------------------------------------------------- voxel hash set


@nb.njit(cache=True, nogil=True)
def _finite_bounds(P):
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for i in range(P.shape[0]):
        for c in range(3):
            v = P[i, c]
            if not np.isfinite(v):
                return False, lo, hi
            if v < lo[c]:
                lo[c] = v
            if v > hi[c]:
                hi[c] = v
    return True, lo, hi


class VoxelGrid:
    """Integer voxel frame for one cloud: keys ``floor(p / rho) - base`` packed in an int64."""

    def __init__(self, points: np.ndarray, rho: float, pad: int = 2):
        ok, pmin, pmax = _finite_bounds(np.ascontiguousarray(points, dtype=np.float64))
        if not ok:
            raise InputError("the cloud contains NaN or infinite coordinates")
        self.rho = float(rho)
        lo = np.floor(pmin / rho).astype(np.int64)
        hi = np.floor(pmax / rho).astype(np.int64)
        self.base = lo - pad
        ext = hi + pad - self.base + 1
        if np.any(ext >= LIM):
            raise InputError(
                f"cloud extent {np.ptp(points, axis=0).max():.1f} is too large for voxel size {rho}: "
                f"at most {LIM - 1} voxels per axis"
            )

    def keys_of(self, points: np.ndarray) -> np.ndarray:
        k = np.floor(np.asarray(points) / self.rho).astype(np.int64) - self.base
        return (k[:, 0] << (2 * BITS)) | (k[:, 1] << BITS) | k[:, 2]

    def centres(self, keys: np.ndarray) -> np.ndarray:
        keys = np.sort(keys)
        m = LIM - 1
        k = np.stack([(keys >> (2 * BITS)) & m, (keys >> BITS) & m, keys & m], axis=1) + self.base
        return (k.astype(np.float64) + 0.5) * self.rho


@nb.njit(cache=True, inline="always")
def _hash(key, mask):
    x = np.uint64(key)
    x = (x ^ (x >> np.uint64(31))) * np.uint64(0x7FB5D329728EA185)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x81DADEF4BC2DD44D)
    return np.int64(x ^ (x >> np.uint64(33))) & mask


@nb.njit(cache=True, nogil=True)
def _hs_insert(table, key, mask):
    # table: int64 open-addressing set, -1 = empty; returns 1 when key was new
    h = _hash(key, mask)
    while True:
        v = table[h]
        if v == key:
            return 0
        if v == -1:
            table[h] = key
            return 1
        h = (h + 1) & mask


@nb.njit(cache=True, nogil=True)
def _hs_items(table, count):
    out = np.empty(count, np.int64)
    m = 0
    for i in range(table.shape[0]):
        if table[i] != -1:
            out[m] = table[i]
            m += 1
    return out[:m]


@nb.njit(cache=True, nogil=True)
def _insert_keys(table, mask, keys):
    c = 0
    for k in keys:
        c += _hs_insert(table, k, mask)
    return c


def new_table(expected: int) -> tuple[np.ndarray, int]:
    """An empty hash set able to take ``expected`` keys at load <= 1/2."""
    cap = 1 << int(np.ceil(np.log2(max(16, 2 * expected + 2))))
    return np.full(cap, -1, dtype=np.int64), cap - 1


def _grow(table: np.ndarray, count: int) -> tuple[np.ndarray, int]:
    keys = _hs_items(table, count)
    t, m = new_table(4 * count)
    _insert_keys(t, m, keys)
    return t, m


@nb.njit(cache=True, inline="always")
def _key3(x, y, z, inv_rho, bx, by, bz):
    kx = np.int64(np.floor(x * inv_rho)) - bx
    ky = np.int64(np.floor(y * inv_rho)) - by
    kz = np.int64(np.floor(z * inv_rho)) - bz
    return (kx << 42) | (ky << 21) | kz


@nb.njit(cache=True, nogil=True)
def _insert_points(table, mask, P, inv_rho, bx, by, bz):
    c = 0
    for i in range(P.shape[0]):
        c += _hs_insert(table, _key3(P[i, 0], P[i, 1], P[i, 2], inv_rho, bx, by, bz), mask)
    return c


@nb.njit(cache=True, nogil=True)
def _sample_triangles(table, mask, P, tri, spacing, inv_rho, bx, by, bz, start, count):
    """Insert the voxel keys of lattice samples of triangles ``start..``.

    Returns (#keys in the set, next triangle); stops early when the set is half full so the
    caller can grow it. The lattice runs along the two edges at the vertex opposite the
    longest edge (n1 x n2 / 2 points, cheap for long thin triangles), plus points along the
    longest edge itself.
    """
    new = count
    limit = (mask + 1) // 2
    cache = np.full(256, -1, np.int64)  # recently seen keys: most lattice samples revisit a voxel
    for t in range(start, tri.shape[0]):
        if new > limit:
            return new, t
        ia, ib, ic = tri[t, 0], tri[t, 1], tri[t, 2]
        lab = (P[ia, 0] - P[ib, 0]) ** 2 + (P[ia, 1] - P[ib, 1]) ** 2 + (P[ia, 2] - P[ib, 2]) ** 2
        lbc = (P[ib, 0] - P[ic, 0]) ** 2 + (P[ib, 1] - P[ic, 1]) ** 2 + (P[ib, 2] - P[ic, 2]) ** 2
        lca = (P[ic, 0] - P[ia, 0]) ** 2 + (P[ic, 1] - P[ia, 1]) ** 2 + (P[ic, 2] - P[ia, 2]) ** 2
        lmax = max(lab, max(lbc, lca))
        if lmax <= spacing * spacing:
            continue  # smaller than the lattice: its vertices (raw points) are already in
        if lmax <= 4.0 * spacing * spacing:
            # at most two lattice steps across: centroid and edge midpoints reach every
            # voxel the triangle can add to its vertices' own
            for wa, wb, wc in ((1.0 / 3, 1.0 / 3, 1.0 / 3), (0.5, 0.5, 0.0), (0.0, 0.5, 0.5), (0.5, 0.0, 0.5)):
                key = _key3(wa * P[ia, 0] + wb * P[ib, 0] + wc * P[ic, 0],
                            wa * P[ia, 1] + wb * P[ib, 1] + wc * P[ic, 1],
                            wa * P[ia, 2] + wb * P[ib, 2] + wc * P[ic, 2], inv_rho, bx, by, bz)
                slot = (key ^ (key >> 21) ^ (key >> 42)) & 255
                if cache[slot] != key:
                    cache[slot] = key
                    new += _hs_insert(table, key, mask)
            continue
        if lbc >= lab and lbc >= lca:
            v0, v1, v2 = ia, ib, ic
        elif lca >= lab:
            v0, v1, v2 = ib, ic, ia
        else:
            v0, v1, v2 = ic, ia, ib
        ox, oy, oz = P[v0, 0], P[v0, 1], P[v0, 2]
        ax, ay, az = P[v1, 0] - ox, P[v1, 1] - oy, P[v1, 2] - oz
        cx, cy, cz = P[v2, 0] - ox, P[v2, 1] - oy, P[v2, 2] - oz
        n1 = max(1, np.int64(np.ceil(np.sqrt(ax * ax + ay * ay + az * az) / spacing)))
        n2 = max(1, np.int64(np.ceil(np.sqrt(cx * cx + cy * cy + cz * cz) / spacing)))
        last = np.int64(-1)
        for i in range(n1 + 1):
            u = i / n1
            jmax = np.int64(np.floor((1.0 - u) * n2 + 1e-9))
            for j in range(jmax + 1):
                w = j / n2
                key = _key3(ox + u * ax + w * cx, oy + u * ay + w * cy, oz + u * az + w * cz,
                            inv_rho, bx, by, bz)
                if key != last:
                    last = key
                    slot = (key ^ (key >> 21) ^ (key >> 42)) & 255
                    if cache[slot] != key:
                        cache[slot] = key
                        new += _hs_insert(table, key, mask)
        dx, dy, dz = cx - ax, cy - ay, cz - az
        n3 = max(1, np.int64(np.ceil(np.sqrt(dx * dx + dy * dy + dz * dz) / spacing)))
        for m in range(n3 + 1):
            w = m / n3
            key = _key3(ox + ax + w * dx, oy + ay + w * dy, oz + az + w * dz, inv_rho, bx, by, bz)
            if key != last:
                last = key
                slot = (key ^ (key >> 21) ^ (key >> 42)) & 255
                if cache[slot] != key:
                    cache[slot] = key
                    new += _hs_insert(table, key, mask)
    return new, tri.shape[0]


def voxelise_surface(points: np.ndarray, triangles: np.ndarray | None, vertices: np.ndarray | None,
                     rho: float, spacing: float, extra_keys: np.ndarray | None = None,
                     grid: VoxelGrid | None = None) -> np.ndarray:
    """Voxel centres (sorted by voxel key) occupied by the raw ``points`` and by lattice
    samples of ``triangles`` (index triples into ``vertices``, default ``points``)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    V = points if vertices is None else np.ascontiguousarray(vertices, dtype=np.float64)
    if grid is None:
        grid = VoxelGrid(points if vertices is None else np.concatenate([points, V]), rho)
    tri = np.zeros((0, 3), np.int64) if triangles is None else np.ascontiguousarray(triangles, dtype=np.int64).reshape(-1, 3)
    n_extra = 0 if extra_keys is None else len(extra_keys)
    table, mask = new_table(len(points) + 2 * len(tri) + n_extra + 1024)
    inv = 1.0 / rho
    bx, by, bz = (int(b) for b in grid.base)
    count = int(_insert_points(table, mask, points, inv, bx, by, bz))
    if n_extra:
        count += int(_insert_keys(table, mask, np.ascontiguousarray(extra_keys, dtype=np.int64)))
    t = 0
    while t < len(tri):
        count, t = _sample_triangles(table, mask, V, tri, spacing, inv, bx, by, bz, t, count)
        count, t = int(count), int(t)
        if t < len(tri):
            table, mask = _grow(table, count)
    return grid.centres(_hs_items(table, count))


# --------------------------------------------------------------------------- MLS
#
# Linear in the number of input points; memory bounded by a slab of the cloud:
#
# 1. one pass over the raw points into a hash map of sub-voxels (rho / 4): per sub-voxel
#    the count and the fixed-point sum of the points' offsets inside it, so the fit point
#    (its centroid) does not depend on the order of the input or on uniform duplicates,
#    and no N-sized temporary is made;
# 2. occupied rho-voxels from the sub-voxels, candidates = their empty 26-neighbours
#    (hash sets);
# 3. fit points bucketed into cells of f = ceil(mls_radius_rho) voxels (CSR, two counting
#    sorts: cell, then a fixed order inside the cell), so a candidate's plane sees its
#    neighbours in the same order whatever the input order;
# 4. one parallel pass over the candidates, grouped by cell: neighbours from the 3 x 3 x 3
#    cells around, Gaussian-weighted moments, plane (3x3 Jacobi), projection, voxel of the
#    projection.
#
# Work: O(N) for pass 1 (hash inserts), O(F + C) for the rest (F fit points <= one per
# (rho/4)^3 of surface, C candidates ~ 4x the occupied voxels). Memory: ~40-200 bytes per
# fit point, so clouds above TILE_POINTS are cut into slabs (``mls_equalize``) and only the
# input itself and one int64 per point are N-sized.

SUB = 4  # sub-voxels per voxel edge for the fit points (rho / 4); a power of two
SUB_SHIFT = 2
FIX = float(1 << 24)  # fixed-point unit of a sub-voxel for the centroid sums


@nb.njit(cache=True, inline="always")
def _hash2(key, sub, mask):
    x = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(sub)
    x = (x ^ (x >> np.uint64(31))) * np.uint64(0x7FB5D329728EA185)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x81DADEF4BC2DD44D)
    return np.int64(x ^ (x >> np.uint64(33))) & mask


@nb.njit(cache=True, nogil=True)
def _sub_insert(tab, mask, vkey, sub, qx, qy, qz, c):
    # tab: (cap, 5) int64 rows [voxel key (-1 = empty), count << 6 | sub id, sum qx, sum qy,
    # sum qz]: one 40-byte row per slot, so that an insert touches one cache line or two
    h = _hash2(vkey, sub, mask)
    while True:
        v = tab[h, 0]
        if v == -1:
            tab[h, 0] = vkey
            tab[h, 1] = (c << 6) | sub
            tab[h, 2] = qx
            tab[h, 3] = qy
            tab[h, 4] = qz
            return 1
        if v == vkey and (tab[h, 1] & 63) == sub:
            tab[h, 1] += c << 6
            tab[h, 2] += qx
            tab[h, 3] += qy
            tab[h, 4] += qz
            return 0
        h = (h + 1) & mask


@nb.njit(cache=True, nogil=True)
def _reduce_points(P, start, rho, bx, by, bz, tab, mask, count):
    """Add points ``start..`` to the sub-voxel map; stops (returns the next index) when the
    map is half full so the caller can grow it."""
    limit = (mask + 1) // 2
    qmax = np.int64(FIX) - 1
    for i in range(start, P.shape[0]):
        if count >= limit:
            return count, i
        # u = p / rho (the division of VoxelGrid.keys_of); 4u is exact, so the voxel of a
        # sub-voxel is exactly floor(u)
        fx = (P[i, 0] / rho) * SUB
        fy = (P[i, 1] / rho) * SUB
        fz = (P[i, 2] / rho) * SUB
        sx = np.int64(np.floor(fx))
        sy = np.int64(np.floor(fy))
        sz = np.int64(np.floor(fz))
        qx = min(np.int64((fx - sx) * FIX), qmax)
        qy = min(np.int64((fy - sy) * FIX), qmax)
        qz = min(np.int64((fz - sz) * FIX), qmax)
        vkey = (((sx >> SUB_SHIFT) - bx) << 42) | (((sy >> SUB_SHIFT) - by) << 21) | ((sz >> SUB_SHIFT) - bz)
        sub = ((sx & (SUB - 1)) * SUB + (sy & (SUB - 1))) * SUB + (sz & (SUB - 1))
        count += _sub_insert(tab, mask, vkey, sub, qx, qy, qz, np.int64(1))
    return count, P.shape[0]


@nb.njit(cache=True, nogil=True)
def _regrow_sub(tab, tab2, mask2):
    for h in range(tab.shape[0]):
        if tab[h, 0] != -1:
            _sub_insert(tab2, mask2, tab[h, 0], tab[h, 1] & 63, tab[h, 2], tab[h, 3], tab[h, 4], tab[h, 1] >> 6)


@nb.njit(cache=True, nogil=True)
def _sub_items(tab, count, rho):
    """Compact the map: voxel key, sub id (the order inside the voxel) and the centroid in
    the grid's local frame (metres from the grid's base corner)."""
    vk = np.empty(count, np.int64)
    sb = np.empty(count, np.int64)
    pos = np.empty((count, 3))
    m = 0
    M = (1 << 21) - 1
    s = rho / SUB
    for h in range(tab.shape[0]):
        key = tab[h, 0]
        if key == -1:
            continue
        sub = tab[h, 1] & 63
        c = (tab[h, 1] >> 6) * FIX
        vk[m] = key
        sb[m] = sub
        kx = (key >> 42) & M
        ky = (key >> 21) & M
        kz = key & M
        ix = sub // (SUB * SUB)
        iy = (sub // SUB) % SUB
        iz = sub % SUB
        pos[m, 0] = (kx * SUB + ix + tab[h, 2] / c) * s
        pos[m, 1] = (ky * SUB + iy + tab[h, 3] / c) * s
        pos[m, 2] = (kz * SUB + iz + tab[h, 4] / c) * s
        m += 1
    return vk, sb, pos


@nb.njit(cache=True, nogil=True)
def _hs_contains(table, key, mask):
    h = _hash(key, mask)
    while True:
        v = table[h]
        if v == key:
            return True
        if v == -1:
            return False
        h = (h + 1) & mask


@nb.njit(cache=True, nogil=True)
def _candidates(occ, otab, omask, ctab, cmask, start, count):
    """Insert the empty 26-neighbours of occupied voxels ``start..`` into the set ``ctab``;
    stops when it is half full (returns the next index)."""
    limit = (cmask + 1) // 2
    M = (1 << 21) - 1
    for i in range(start, occ.shape[0]):
        if count >= limit:
            return count, i
        key = occ[i]
        kx = (key >> 42) & M
        ky = (key >> 21) & M
        kz = key & M
        for a in range(-1, 2):
            for b in range(-1, 2):
                for c in range(-1, 2):
                    if a == 0 and b == 0 and c == 0:
                        continue
                    x, y, z = kx + a, ky + b, kz + c
                    if x < 0 or y < 0 or z < 0 or x > M or y > M or z > M:
                        continue
                    nk = (x << 42) | (y << 21) | z
                    if not _hs_contains(otab, nk, omask):
                        count += _hs_insert(ctab, nk, cmask)
    return count, occ.shape[0]


@nb.njit(cache=True, nogil=True)
def _cell_index(vk, sb, pos, f):
    """CSR of the fit points by cells of ``f`` voxels, in a fixed order inside each cell.

    Returns (cell hash table, its mask, cell start (n_cells + 1), positions in CSR order).
    """
    n = vk.shape[0]
    M = (1 << 21) - 1
    cap = 16
    while cap < 2 * n + 2:
        cap *= 2
    ctab = np.full(cap, -1, np.int64)
    cid = np.full(cap, -1, np.int64)
    cmask = cap - 1
    cell = np.empty(n, np.int64)
    local = np.empty(n, np.int64)
    n_cells = 0
    for i in range(n):
        key = vk[i]
        kx = (key >> 42) & M
        ky = (key >> 21) & M
        kz = key & M
        ck = ((kx // f) << 42) | ((ky // f) << 21) | (kz // f)
        local[i] = (((kx % f) * f + (ky % f)) * f + (kz % f)) * (SUB * SUB * SUB) + sb[i]
        h = _hash(ck, cmask)
        while True:
            v = ctab[h]
            if v == ck:
                cell[i] = cid[h]
                break
            if v == -1:
                ctab[h] = ck
                cid[h] = n_cells
                cell[i] = n_cells
                n_cells += 1
                break
            h = (h + 1) & cmask
    # stable counting sort by the local key, then by cell: CSR sorted by (cell, local)
    L = f * f * f * SUB * SUB * SUB
    cnt = np.zeros(L + 1, np.int64)
    for i in range(n):
        cnt[local[i] + 1] += 1
    for j in range(L):
        cnt[j + 1] += cnt[j]
    ord1 = np.empty(n, np.int64)
    for i in range(n):
        ord1[cnt[local[i]]] = i
        cnt[local[i]] += 1
    start = np.zeros(n_cells + 1, np.int64)
    for i in range(n):
        start[cell[i] + 1] += 1
    for j in range(n_cells):
        start[j + 1] += start[j]
    fill = start[:-1].copy()
    out = np.empty((n, 3))
    for t in range(n):
        i = ord1[t]
        c = cell[i]
        out[fill[c]] = pos[i]
        fill[c] += 1
    return ctab, cid, cmask, start, out


@nb.njit(cache=True, inline="always")
def _jrot(app, aqq, apq, arp, arq, v0p, v0q, v1p, v1q, v2p, v2q):
    # one Jacobi rotation zeroing a_pq of a symmetric 3x3 (r the third index), and the
    # same rotation of the eigenvector columns p, q (Numerical Recipes' convention)
    theta = (aqq - app) / (2.0 * apq)
    t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
    if theta < 0:
        t = -t
    c = 1.0 / np.sqrt(t * t + 1.0)
    s = t * c
    return (app - t * apq, aqq + t * apq, c * arp - s * arq, s * arp + c * arq,
            c * v0p - s * v0q, s * v0p + c * v0q, c * v1p - s * v1q, s * v1p + c * v1q,
            c * v2p - s * v2q, s * v2p + c * v2q)


@nb.njit(cache=True, nogil=True)
def _eig3_smallest(a00, a01, a02, a11, a12, a22):
    """Smallest eigenvalue, trace and unit eigenvector of a symmetric 3x3 matrix (cyclic
    Jacobi on scalars: no allocation, no LAPACK call). Returns (lam_min, trace, nx, ny, nz)."""
    v00, v01, v02 = 1.0, 0.0, 0.0
    v10, v11, v12 = 0.0, 1.0, 0.0
    v20, v21, v22 = 0.0, 0.0, 1.0
    tr = a00 + a11 + a22
    scale = a00 * a00 + a11 * a11 + a22 * a22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)
    for _sweep in range(16):
        off = a01 * a01 + a02 * a02 + a12 * a12
        if off <= 1e-32 * scale or off == 0.0:
            break
        if a01 != 0.0:  # (p, q, r) = (0, 1, 2)
            a00, a11, a02, a12, v00, v01, v10, v11, v20, v21 = _jrot(
                a00, a11, a01, a02, a12, v00, v01, v10, v11, v20, v21)
            a01 = 0.0
        if a02 != 0.0:  # (0, 2, 1)
            a00, a22, a01, a12, v00, v02, v10, v12, v20, v22 = _jrot(
                a00, a22, a02, a01, a12, v00, v02, v10, v12, v20, v22)
            a02 = 0.0
        if a12 != 0.0:  # (1, 2, 0)
            a11, a22, a01, a02, v01, v02, v11, v12, v21, v22 = _jrot(
                a11, a22, a12, a01, a02, v01, v02, v11, v12, v21, v22)
            a12 = 0.0
    if a00 <= a11 and a00 <= a22:
        return a00, tr, v00, v10, v20
    if a11 <= a22:
        return a11, tr, v01, v11, v21
    return a22, tr, v02, v12, v22


@nb.njit(cache=True, nogil=True)
def _group_by_cell(cand, f):
    """Candidates grouped by their cell of ``f`` voxels (hash, linear): (order, group start)."""
    n = cand.shape[0]
    M = (1 << 21) - 1
    cap = 16
    while cap < 2 * n + 2:
        cap *= 2
    tab = np.full(cap, -1, np.int64)
    gid = np.empty(cap, np.int64)
    mask = cap - 1
    g = np.empty(n, np.int64)
    ng = 0
    for i in range(n):
        key = cand[i]
        ck = ((((key >> 42) & M) // f) << 42) | ((((key >> 21) & M) // f) << 21) | ((key & M) // f)
        h = _hash(ck, mask)
        while True:
            v = tab[h]
            if v == ck:
                g[i] = gid[h]
                break
            if v == -1:
                tab[h] = ck
                gid[h] = ng
                g[i] = ng
                ng += 1
                break
            h = (h + 1) & mask
    start = np.zeros(ng + 1, np.int64)
    for i in range(n):
        start[g[i] + 1] += 1
    for j in range(ng):
        start[j + 1] += start[j]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[g[i]]] = i
        fill[g[i]] += 1
    return order, start


@nb.njit(cache=True, parallel=True, nogil=True)
def _mls_candidates(cand, rho, r, f, ctab, cid, cmask, start, fit, otab, omask,
                    max_offset, planarity, min_nn):
    """Project each candidate voxel centre onto the Gaussian-weighted plane of the fit
    points within ``h = r * rho``; returns the key of the voxel it lands in when that voxel
    is empty and the neighbourhood is planar (smallest-eigenvalue share <= planarity) with
    the projection within ``max_offset * h`` of the weighted centroid, else -1.

    Candidates are processed per cell of ``f >= r`` voxels: every candidate of a cell finds
    its neighbours in the same 3 x 3 x 3 cells, gathered once into a buffer (in the fixed
    cell / CSR order, so the sums do not depend on the input order)."""
    q = cand.shape[0]
    out = np.full(q, -1, np.int64)
    order, gstart = _group_by_cell(cand, f)
    M = (1 << 21) - 1
    h = r * rho
    h2 = h * h
    inv2s2 = 1.0 / (2.0 * (0.5 * h) ** 2)
    lim = max_offset * h
    for g in nb.prange(gstart.shape[0] - 1):
        key0 = cand[order[gstart[g]]]
        gx = ((key0 >> 42) & M) // f
        gy = ((key0 >> 21) & M) // f
        gz = (key0 & M) // f
        # the ball of a candidate in cell g (voxel k, g*f <= k < g*f + f, r <= f) lies in
        # cells g-1..g+1 on each axis
        cells = np.empty(27, np.int64)
        clo = np.empty((27, 3))  # lower corner of each cell, local metres
        nc = 0
        total = 0
        cw = f * rho
        for cx in range(max(gx - 1, 0), gx + 2):
            for cy in range(max(gy - 1, 0), gy + 2):
                for cz in range(max(gz - 1, 0), gz + 2):
                    ck = (cx << 42) | (cy << 21) | cz
                    hh = _hash(ck, cmask)
                    while True:
                        v = ctab[hh]
                        if v == ck:
                            c = cid[hh]
                            cells[nc] = c
                            clo[nc, 0] = cx * cw
                            clo[nc, 1] = cy * cw
                            clo[nc, 2] = cz * cw
                            nc += 1
                            total += start[c + 1] - start[c]
                            break
                        if v == -1:
                            break
                        hh = (hh + 1) & cmask
        if total < min_nn:
            continue
        buf = np.empty((total, 3))
        bstart = np.empty(nc + 1, np.int64)
        m = 0
        for t in range(nc):
            c = cells[t]
            bstart[t] = m
            for j in range(start[c], start[c + 1]):
                buf[m, 0] = fit[j, 0]
                buf[m, 1] = fit[j, 1]
                buf[m, 2] = fit[j, 2]
                m += 1
        bstart[nc] = m
        for t in range(gstart[g], gstart[g + 1]):
            i = order[t]
            key = cand[i]
            Cx = (((key >> 42) & M) + 0.5) * rho
            Cy = (((key >> 21) & M) + 0.5) * rho
            Cz = ((key & M) + 0.5) * rho
            n_in = 0
            w0 = 0.0
            sx = sy = sz = 0.0
            sxx = sxy = sxz = syy = syz = szz = 0.0
            for t2 in range(nc):
                # skip a cell whose box lies beyond h (its points would all fail below)
                ex = max(clo[t2, 0] - Cx, 0.0, Cx - clo[t2, 0] - cw)
                ey = max(clo[t2, 1] - Cy, 0.0, Cy - clo[t2, 1] - cw)
                ez = max(clo[t2, 2] - Cz, 0.0, Cz - clo[t2, 2] - cw)
                if ex * ex + ey * ey + ez * ez > h2:
                    continue
                for j in range(bstart[t2], bstart[t2 + 1]):
                    dx = buf[j, 0] - Cx
                    dy = buf[j, 1] - Cy
                    dz = buf[j, 2] - Cz
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 > h2:
                        continue
                    w = np.exp(-d2 * inv2s2)
                    n_in += 1
                    w0 += w
                    wx = w * dx
                    wy = w * dy
                    sx += wx
                    sy += wy
                    sz += w * dz
                    sxx += wx * dx
                    sxy += wx * dy
                    sxz += wx * dz
                    syy += wy * dy
                    syz += wy * dz
                    szz += w * dz * dz
            if n_in < min_nn or w0 <= 1e-12:
                continue
            mx, my, mz = sx / w0, sy / w0, sz / w0
            lam, tr, nx, ny, nz = _eig3_smallest(sxx / w0 - mx * mx, sxy / w0 - mx * my, sxz / w0 - mx * mz,
                                                 syy / w0 - my * my, syz / w0 - my * mz, szz / w0 - mz * mz)
            if tr <= 0 or lam / tr > planarity:
                continue
            # the candidate centre is the origin of (dx, dy, dz): project it onto the plane
            # through the weighted centroid m
            d = -(mx * nx + my * ny + mz * nz)
            px = -d * nx
            py = -d * ny
            pz = -d * nz
            off = np.sqrt((px - mx) ** 2 + (py - my) ** 2 + (pz - mz) ** 2)
            if off > lim:
                continue
            vx = np.int64(np.floor((Cx + px) / rho))
            vy = np.int64(np.floor((Cy + py) / rho))
            vz = np.int64(np.floor((Cz + pz) / rho))
            if vx < 0 or vy < 0 or vz < 0 or vx > M or vy > M or vz > M:
                continue
            nk = (vx << 42) | (vy << 21) | vz
            if not _hs_contains(otab, nk, omask):
                out[i] = nk
    return out


def subvoxel_fit_points(points: np.ndarray, grid: VoxelGrid):
    """Pass 1 of the MLS: (voxel key, sub id, centroid in the grid's local frame) per
    occupied rho/4 sub-voxel, in one hash pass over ``points`` (no N-sized temporaries; the
    map starts small and doubles, so it holds 2-4 slots per sub-voxel)."""
    n = len(points)
    cap = 1 << 14
    tab = np.full((cap, 5), -1, np.int64)
    bx, by, bz = (int(b) for b in grid.base)
    count, i = 0, 0
    while True:
        count, i = _reduce_points(points, i, grid.rho, bx, by, bz, tab, cap - 1, count)
        count, i = int(count), int(i)
        if i >= n:
            break
        cap *= 2
        tab2 = np.full((cap, 5), -1, np.int64)
        _regrow_sub(tab, tab2, cap - 1)
        tab = tab2
    return _sub_items(tab, count, grid.rho)


def _key_set(keys: np.ndarray) -> tuple[np.ndarray, int, int]:
    table, mask = new_table(len(keys))
    count = int(_insert_keys(table, mask, keys))
    return table, mask, count


def _axis_range(keys: np.ndarray, axis: int, lo: int, hi: int) -> np.ndarray:
    k = (keys >> (42 - 21 * axis)) & (LIM - 1)
    return keys[(k >= lo) & (k < hi)]


def _mls_keys(points: np.ndarray, grid: VoxelGrid, config, interior: tuple[int, int, int] | None = None
              ) -> np.ndarray:
    """Voxel keys (relative to ``grid.base``) of the MLS SEM of ``points``: the occupied
    voxels and the new ones filled by projecting candidates. ``interior = (axis, lo, hi)``
    keeps only the voxels / candidates with ``lo <= key[axis] < hi`` (a tile whose points
    include a halo around that range; see ``mls_equalize``)."""
    rho = grid.rho
    r = float(config.mls_radius_rho)
    vk, sb, fit = subvoxel_fit_points(points, grid)
    otab, omask, n_occ = _key_set(vk)
    occupied = _hs_items(otab, n_occ)
    ctab, cmask = new_table(4 * n_occ)
    count, i = 0, 0
    while True:
        count, i = _candidates(occupied, otab, omask, ctab, cmask, i, count)
        count, i = int(count), int(i)
        if i >= len(occupied):
            break
        ctab, cmask = _grow(ctab, count)
    cand = _hs_items(ctab, count)
    del ctab
    if interior is not None:
        occupied = _axis_range(occupied, *interior)
        cand = _axis_range(cand, *interior)
    f = max(1, int(np.ceil(r - 1e-9)))
    cell_tab, cell_id, cell_mask, start, fit_csr = _cell_index(vk, sb, fit, f)
    del vk, sb, fit
    new = _mls_candidates(cand, rho, r, f, cell_tab, cell_id, cell_mask, start, fit_csr, otab, omask,
                          float(config.mls_max_offset), float(config.mls_planarity), 6)
    new = new[new >= 0]
    return np.concatenate([occupied, np.unique(new)])


# clouds of more points than this are cut into slabs along their longest axis, each with a
# halo of whole voxels, so that the memory of the MLS is bounded by the slab, not the cloud
TILE_POINTS = 1_000_000


@nb.njit(cache=True, nogil=True)
def _axis_columns(P, rho, axis, b, n_cols):
    # points per voxel column along ``axis`` (key floor(p / rho) - b)
    cnt = np.zeros(n_cols, np.int64)
    for i in range(P.shape[0]):
        cnt[np.int64(np.floor(P[i, axis] / rho)) - b] += 1
    return cnt


@nb.njit(cache=True, nogil=True)
def _slab_order(P, rho, axis, b, col_slab, n_slabs):
    """Counting sort of the points by slab: (order (N,) int64, slab start (n_slabs + 1))."""
    n = P.shape[0]
    start = np.zeros(n_slabs + 1, np.int64)
    sl = np.empty(n, np.int32)
    for i in range(n):
        s = col_slab[np.int64(np.floor(P[i, axis] / rho)) - b]
        sl[i] = s
        start[s + 1] += 1
    for j in range(n_slabs):
        start[j + 1] += start[j]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[sl[i]]] = i
        fill[sl[i]] += 1
    return order, start


@nb.njit(cache=True, nogil=True)
def _gather_slab(P, order, i0, i1, rho, axis, b, lo, hi):
    # the points of order[i0:i1] whose column (relative to b) is in [lo, hi), copied
    m = 0
    for t in range(i0, i1):
        k = np.int64(np.floor(P[order[t], axis] / rho)) - b
        if k >= lo and k < hi:
            m += 1
    out = np.empty((m, 3))
    m = 0
    for t in range(i0, i1):
        i = order[t]
        k = np.int64(np.floor(P[i, axis] / rho)) - b
        if k >= lo and k < hi:
            out[m, 0] = P[i, 0]
            out[m, 1] = P[i, 1]
            out[m, 2] = P[i, 2]
            m += 1
    return out


def _slabs(counts: np.ndarray, max_points: int, min_width: int) -> list[tuple[int, int]]:
    """Column ranges [lo, hi) holding at most ``max_points`` points each (a single column
    with more stays one slab), at least ``min_width`` columns wide."""
    out = []
    cum = np.concatenate([[0], np.cumsum(counts)])
    lo, n = 0, len(counts)
    while lo < n:
        hi = int(np.searchsorted(cum, cum[lo] + max_points, side="right")) - 1
        hi = min(n, max(hi, lo + min_width))
        out.append((lo, hi))
        lo = hi
    return out


def mls_equalize(points: np.ndarray, config, *, tile_points: int | None = None) -> np.ndarray:
    """MLS SEM of an unorganised cloud: raw voxels plus the empty neighbour voxels whose
    centre projects onto the local surface (holes of about a voxel are filled; nothing is
    added beyond the data's boundary or farther than ``mls_radius_rho * rho`` from it).

    The planes are fitted to the centroids of the occupied rho/4 sub-voxels (a bounded
    density whatever the input's), so the cost is one linear hash pass over the points plus
    work proportional to the occupied surface; the result does not depend on the order of
    the points or on (uniformly) duplicated points.

    Clouds of more than ``tile_points`` (default ``TILE_POINTS``) points are processed in
    slabs along their longest axis: a counting sort of the points by slab (one int64 per
    point), then per slab its points plus a halo of ``ceil(mls_radius_rho) + 2`` voxels
    (everything a candidate of the slab reads: its 26 neighbours, the fit points within
    the radius, the voxel its projection lands in). The result is identical to one pass.
    """
    rho = float(config.voxel_size)
    r = float(config.mls_radius_rho)
    tile_points = TILE_POINTS if tile_points is None else int(tile_points)
    points = np.ascontiguousarray(points, dtype=np.float64)
    halo = int(np.ceil(r)) + 2
    grid = VoxelGrid(points, rho, pad=halo + 2)
    if len(points) <= tile_points:
        return grid.centres(_mls_keys(points, grid, config))
    ok, pmin, pmax = _finite_bounds(points)
    kmin, kmax = np.floor(pmin / rho).astype(np.int64), np.floor(pmax / rho).astype(np.int64)
    axis = int(np.argmax(kmax - kmin))
    b = int(kmin[axis])
    counts = _axis_columns(points, rho, axis, b, int(kmax[axis] - b + 1))
    slabs = _slabs(counts, tile_points, min_width=8 * halo)
    if len(slabs) == 1:
        return grid.centres(_mls_keys(points, grid, config))
    col_slab = np.empty(len(counts), np.int64)
    for s, (lo, hi) in enumerate(slabs):
        col_slab[lo:hi] = s
    order, start = _slab_order(points, rho, axis, b, col_slab, len(slabs))
    off = b - int(grid.base[axis])  # column c (relative to b) has relative key c + off
    parts = []
    for s, (lo, hi) in enumerate(slabs):
        # slabs are >= 8 halos wide, so the halo lies in the neighbouring slabs only
        i0, i1 = start[max(s - 1, 0)], start[min(s + 2, len(slabs))]
        sub = _gather_slab(points, order, i0, i1, rho, axis, b, lo - halo, hi + halo)
        # the outer slabs also own the candidates beyond the data (columns -1 and n)
        ilo = -LIM if s == 0 else lo + off
        ihi = 2 * LIM if s == len(slabs) - 1 else hi + off
        parts.append(_mls_keys(sub, grid, config, interior=(axis, ilo, ihi)))
        del sub
    del order
    keys = np.concatenate(parts)
    return grid.centres(np.unique(keys))


# --------------------------------------------------------------------------- Poisson


def _open3d():
    try:
        import open3d as o3d  # noqa: PLC0415 - optional, heavy
    except ImportError:
        raise InputError(
            "sem.method=poisson needs Open3D, which is not installed: pip install 'umereg[open3d]' "
            "(or use sem.method=mls / auto)"
        ) from None
    return o3d


def poisson_equalize(points: np.ndarray, config, *, sensor_origin: np.ndarray | None = None) -> np.ndarray:
    """Screened-Poisson SEM (Open3D): normals (oriented towards ``sensor_origin`` when given,
    else by a consistent tangent plane), Poisson mesh at an octree depth matched to rho,
    triangles with a vertex farther than ``trim_rho * rho`` from the raw points cut, the rest
    sampled with the raw points into rho-voxels."""
    from umereg.geometry import KDTree, voxel_downsample

    o3d = _open3d()
    rho = config.voxel_size
    points = np.ascontiguousarray(points, dtype=np.float64)
    sub, _ = voxel_downsample(points, rho / 2.0)
    if len(sub) < 20:
        raise InputError("poisson SEM needs at least 20 points (after thinning to rho/2)")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sub))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * rho, max_nn=30))
    if sensor_origin is not None:
        pcd.orient_normals_towards_camera_location(np.asarray(sensor_origin, dtype=np.float64))
    else:
        pcd.orient_normals_consistent_tangent_plane(12)
    depth = config.poisson_depth
    if depth == 0:
        extent = float(np.ptp(sub, axis=0).max())
        depth = int(np.clip(np.ceil(np.log2(max(extent / rho, 2.0))), 5, 10))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, _dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, scale=1.1, linear_fit=False, n_threads=1)
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.triangles, dtype=np.int64)
    if len(V) == 0 or len(F) == 0:
        return voxelise_surface(points, None, None, rho, config.sample_spacing * rho)
    d, _ = KDTree(sub).nearest(V)
    keep_v = d <= config.trim_rho * rho
    F = F[keep_v[F].all(axis=1)]
    # the mesh may reach past the raw bounding box: grid over both
    return voxelise_surface(points, F, V, rho, config.sample_spacing * rho)
