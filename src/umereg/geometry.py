"""Geometry helpers: SE(3), voxel grids and neighbourhood search.

Conventions: points are (N, 3) float arrays in metres; a 4x4 ``T_b_a`` maps points from
frame ``a`` into frame ``b`` (x_b = R x_a + t).
"""

from __future__ import annotations

import numba as nb
import napf
import numpy as np

# --------------------------------------------------------------------------- SE(3)


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotation(s) (..., 3, 3) and translation(s) (..., 3) into (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) (..., 4, 4) without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points (keeps the input dtype)."""
    T = np.asarray(T)
    p = np.asarray(points)
    R = T[:3, :3].astype(p.dtype if p.dtype.kind == "f" else np.float64)
    t = T[:3, 3].astype(R.dtype)
    return p @ R.T + t


def translation_T(t: np.ndarray) -> np.ndarray:
    """4x4 pure translation."""
    return make_T(np.eye(3), np.asarray(t, dtype=np.float64))


def rotation_z(angle_deg: float) -> np.ndarray:
    """3x3 rotation about +z (yaw) by ``angle_deg`` degrees."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle_to_R(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues' formula."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * (K @ K)


def random_rotation(rng: np.random.Generator, angle_deg: float | None = None) -> np.ndarray:
    """A random 3x3 rotation: uniform on SO(3), or about a random axis by ``angle_deg``."""
    if angle_deg is None:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
    return axis_angle_to_R(rng.normal(size=3), np.deg2rad(angle_deg))


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Single-angle magnitude arccos((tr R - 1) / 2) in degrees, for (..., 3, 3).

    Evaluated as 2 arcsin(||R - I||_F / (2 sqrt 2)), well conditioned near zero.
    """
    R = np.asarray(R, dtype=np.float64)
    chord = np.linalg.norm(R - np.eye(3), axis=(-2, -1)) / (2.0 * np.sqrt(2.0))
    return np.degrees(2.0 * np.arcsin(np.clip(chord, 0.0, 1.0)))


def project_to_SO3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to each (..., 3, 3) matrix."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


# --------------------------------------------------------------------------- voxel grid


def voxel_keys(points: np.ndarray, voxel_size: float, origin: np.ndarray | None = None) -> np.ndarray:
    """Integer voxel indices (N, 3) int64 of ``floor((p - origin) / voxel_size)``."""
    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    return np.floor((np.asarray(points, dtype=np.float64) - origin) / voxel_size).astype(np.int64)


@nb.njit(cache=True, nogil=True)
def _voxel_bounds(points, order, voxel_size):
    # per-axis min / max of floor(p / voxel_size) (the int64 keys of voxel_keys, origin 0)
    lo = np.full(3, np.iinfo(np.int64).max, np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, np.int64)
    for t in range(order.shape[0] if order.shape[0] else points.shape[0]):
        i = order[t] if order.shape[0] else t
        for c in range(3):
            k = np.int64(np.floor(np.float64(points[i, c]) / voxel_size))
            if k < lo[c]:
                lo[c] = k
            if k > hi[c]:
                hi[c] = k
    return lo, hi


@nb.njit(cache=True, nogil=True)
def _voxel_first(points, order, voxel_size, lo, d1, d2, tkey, tval, mask, start, count):
    """Insert flat voxel keys of rows ``start..`` (in ``order`` when given) into the hash
    map key -> first row; stops when half full (returns the next position)."""
    limit = (mask + 1) // 2
    n = order.shape[0] if order.shape[0] else points.shape[0]
    for t in range(start, n):
        if count >= limit:
            return count, t
        i = order[t] if order.shape[0] else t
        k0 = np.int64(np.floor(np.float64(points[i, 0]) / voxel_size)) - lo[0]
        k1 = np.int64(np.floor(np.float64(points[i, 1]) / voxel_size)) - lo[1]
        k2 = np.int64(np.floor(np.float64(points[i, 2]) / voxel_size)) - lo[2]
        key = (k0 * d1 + k1) * d2 + k2
        x = np.uint64(key)
        x = (x ^ (x >> np.uint64(31))) * np.uint64(0x7FB5D329728EA185)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x81DADEF4BC2DD44D)
        h = np.int64(x ^ (x >> np.uint64(33))) & mask
        while True:
            v = tkey[h]
            if v == key:
                break
            if v == -1:
                tkey[h] = key
                tval[h] = i
                count += 1
                break
            h = (h + 1) & mask
    return count, n


def _voxel_first_index(points: np.ndarray, order: np.ndarray | None, voxel_size: float) -> np.ndarray | None:
    """Row of the first point (in ``order``) of every voxel, sorted by voxel key; one hash
    pass (linear in N, no N-sized temporaries). None when the keys do not fit an int64."""
    o = np.zeros(0, np.int64) if order is None else np.ascontiguousarray(order, dtype=np.int64)
    lo, hi = _voxel_bounds(points, o, float(voxel_size))
    dims = hi - lo + 1
    if np.prod(dims.astype(np.float64)) >= 2**62:
        return None
    n = len(points)
    cap = 1 << int(np.ceil(np.log2(max(64, 2 * min(n, 1 << 16) + 2))))
    tkey = np.full(cap, -1, np.int64)
    tval = np.zeros(cap, np.int64)
    count, t = 0, 0
    while True:
        count, t = _voxel_first(points, o, float(voxel_size), lo, int(dims[1]), int(dims[2]),
                                tkey, tval, cap - 1, t, count)
        count, t = int(count), int(t)
        if t >= n:
            break
        vals = tval[tkey != -1]
        cap *= 4
        tkey = np.full(cap, -1, np.int64)
        tval = np.zeros(cap, np.int64)
        # re-insert the kept (key -> first row) pairs: rows of the kept points, in order
        rows = np.ascontiguousarray(vals)
        c2, _ = _voxel_first(points, rows, float(voxel_size), lo, int(dims[1]), int(dims[2]),
                             tkey, tval, cap - 1, 0, 0)
        assert int(c2) == count
    used = tkey != -1
    keys, vals = tkey[used], tval[used]
    return vals[np.argsort(keys)]


def voxel_downsample(
    points: np.ndarray,
    voxel_size: float,
    *,
    snap_to_centre: bool = False,
    seed: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Keep one point per ``voxel_size`` voxel.

    The kept point is the first one in input order, or a seeded random one when ``seed`` is
    given. With ``snap_to_centre`` the kept point is replaced by its voxel's centre (the
    SEM's "one point per rho-voxel snapped to the voxel centre").

    Returns ``(points_out (V, 3), index (V,))``; ``index`` points into the input rows of the
    kept points (so attributes can follow). Output order is sorted by voxel key, so it is
    deterministic. Linear in N (one hash pass, then a sort of the V kept voxels).
    """
    points = np.asarray(points)
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    n = len(points)
    if n == 0:
        return points[:0].copy(), np.zeros(0, dtype=np.int64)
    order = None if seed is None else np.random.default_rng(seed).permutation(n)
    index = None
    if points.ndim == 2 and points.shape[1] == 3 and points.dtype.kind == "f":
        index = _voxel_first_index(np.ascontiguousarray(points), order, voxel_size)
    if index is None:  # enormous extents, integer input, or more than 3 columns (all are keys)
        order_ = np.arange(n) if order is None else order
        keys = voxel_keys(points[order_], voxel_size)
        keys -= keys.min(axis=0)
        dims = keys.max(axis=0) + 1
        if np.prod(dims.astype(np.float64)) < 2**62:
            flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
            _, first = np.unique(flat, return_index=True)
        else:
            _, first = np.unique(keys, axis=0, return_index=True)
        index = order_[first]
    if snap_to_centre:
        k = voxel_keys(points[index], voxel_size)
        out = (k.astype(np.float64) + 0.5) * voxel_size
        out = out.astype(points.dtype if points.dtype.kind == "f" else np.float64)
    else:
        out = points[index].copy()
    return out, index


# --------------------------------------------------------------------------- kd-tree


class KDTree:
    """Thin wrapper over napf's kd-tree (float64, squared-L2) with a fixed thread count."""

    def __init__(self, points: np.ndarray, n_threads: int = 0):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if len(self.points) == 0:
            raise ValueError("cannot build a kd-tree on an empty cloud")
        self.n_threads = n_threads or nb.config.NUMBA_NUM_THREADS
        self._tree = napf.KDT(self.points, metric=2, nthread=self.n_threads)

    # napf's tree cannot be pickled: send the points, rebuild the tree on arrival (batch
    # engines pass prepared clouds between processes)
    def __getstate__(self) -> dict:
        return {"points": self.points, "n_threads": self.n_threads}

    def __setstate__(self, state: dict) -> None:
        self.points, self.n_threads = state["points"], state["n_threads"]
        self._tree = napf.KDT(self.points, metric=2, nthread=self.n_threads)

    def knn(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """k nearest neighbours: ``(distances (Q, k) float64 in metres, indices (Q, k) int64)``."""
        q = np.ascontiguousarray(queries, dtype=np.float64)
        k = int(min(k, len(self.points)))
        if len(q) == 0:
            return np.zeros((0, k)), np.zeros((0, k), dtype=np.int64)
        d2, idx = self._tree.knn_search(q, k, nthread=self.n_threads)
        return np.sqrt(np.asarray(d2)), np.asarray(idx).astype(np.int64)

    def nearest(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest neighbour: ``(distance (Q,), index (Q,))``."""
        d, i = self.knn(queries, 1)
        return d[:, 0], i[:, 0]


# --------------------------------------------------------------------------- radius search


@nb.njit(cache=True, nogil=True)
def hash_slot(key, mask):
    """Home slot of an int64 ``key`` in a power-of-two open-addressing table (``mask`` = size - 1)."""
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    return np.int64((h >> np.uint64(20)) & np.uint64(mask))


@nb.njit(cache=True, nogil=True)
def hash_table(keys):
    """Open-addressing (linear probing) table of distinct int64 ``keys`` >= 0: ``(table_keys,
    table_values)`` of a power-of-two size >= 2 len(keys), empty slots -1; ``table_values``
    holds each key's row. Look up with :func:`hash_slot` and probing until the key or -1."""
    size = 16
    while size < 2 * len(keys):
        size *= 2
    table_keys = np.full(size, -1, np.int64)
    table_vals = np.full(size, -1, np.int64)
    mask = size - 1
    for i in range(len(keys)):
        s = hash_slot(keys[i], mask)
        while table_keys[s] != -1:
            s = (s + 1) & mask
        table_keys[s] = keys[i]
        table_vals[s] = i
    return table_keys, table_vals


@nb.njit(cache=True, inline="always")
def _mix64(x: np.uint64) -> np.uint64:
    # splitmix64 finaliser: a fast, well-mixed hash for deterministic random subsets
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@nb.njit(cache=True)
def _build_cell_index(cells: np.ndarray):
    # cells: (N,) int64 cell key per point -> (sorted unique keys, start, count, order)
    order = np.argsort(cells, kind="mergesort")
    sc = cells[order]
    n = len(sc)
    n_unique = 1
    for i in range(1, n):
        if sc[i] != sc[i - 1]:
            n_unique += 1
    keys = np.empty(n_unique, np.int64)
    start = np.empty(n_unique, np.int64)
    count = np.zeros(n_unique, np.int64)
    u = 0
    keys[0] = sc[0]
    start[0] = 0
    for i in range(n):
        if i > 0 and sc[i] != sc[i - 1]:
            u += 1
            keys[u] = sc[i]
            start[u] = i
        count[u] += 1
    return keys, start, count, order


@nb.njit(cache=True, inline="always")
def _kth_smallest(a, n, k):
    # in place: a[:n] is permuted; returns the k-th smallest (0-based) of a[:n] (Hoare's selection)
    lo = 0
    hi = n - 1
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return a[k]
    return a[k]


@nb.njit(cache=True, parallel=True)
def _radius_search(points, queries, radius, max_nn, seed, query_ids, dims, keys, start, count, order,
                   qcell, gstart, qorder, out_idx, out_cnt):
    # one group of queries per cell (qorder[gstart[g]:gstart[g + 1]], all in cell qcell): the
    # points of the 27 cells around it are gathered once, in a fixed cell order, and each query
    # of the group filters that list - ~35 % faster than a cell lookup per query (docs/timings.md),
    # with the same neighbours in the same order
    r2 = radius * radius
    ng = gstart.shape[0] - 1
    for g in nb.prange(ng):
        q0 = qorder[gstart[g]]
        cx, cy, cz = qcell[q0, 0], qcell[q0, 1], qcell[q0, 2]
        # the occupied cells among the 27 around it, in a fixed order, and their point count
        slots = np.empty(27, np.int64)
        n_slots = 0
        total = 0
        for dx in range(-1, 2):
            x = cx + dx
            if x < 0 or x >= dims[0]:
                continue
            for dy in range(-1, 2):
                y = cy + dy
                if y < 0 or y >= dims[1]:
                    continue
                for dz in range(-1, 2):
                    z = cz + dz
                    if z < 0 or z >= dims[2]:
                        continue
                    key = (x * dims[1] + y) * dims[2] + z
                    j = np.searchsorted(keys, key)
                    if j < keys.shape[0] and keys[j] == key:
                        slots[n_slots] = j
                        n_slots += 1
                        total += count[j]
        if total == 0:
            continue
        cand = np.empty(total, np.int64)
        m = 0
        for u in range(n_slots):
            j = slots[u]
            for s in range(start[j], start[j] + count[j]):
                cand[m] = order[s]
                m += 1
        cx_ = np.empty(total)  # the candidates' coordinates, contiguous for the group's queries
        cy_ = np.empty(total)
        cz_ = np.empty(total)
        for s in range(total):
            p = cand[s]
            cx_[s] = points[p, 0]
            cy_[s] = points[p, 1]
            cz_[s] = points[p, 2]
        buf = np.empty(total, np.int64)
        hk = np.empty(total, np.uint64)
        scratch = np.empty(total, np.uint64)
        for a in range(gstart[g], gstart[g + 1]):
            qi = qorder[a]
            qx, qy, qz = queries[qi, 0], queries[qi, 1], queries[qi, 2]
            n = 0
            for s in range(total):
                ddx = cx_[s] - qx
                ddy = cy_[s] - qy
                ddz = cz_[s] - qz
                if ddx * ddx + ddy * ddy + ddz * ddz <= r2:
                    buf[n] = cand[s]
                    n += 1
            if n <= max_nn:
                # cells are visited in a fixed order, so the output order is deterministic
                for s in range(n):
                    out_idx[qi, s] = buf[s]
                out_cnt[qi] = n
            else:
                # deterministic random subset: keep the max_nn smallest hash(seed, query, point),
                # found by one O(n) selection instead of a sort
                base = _mix64(np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(query_ids[qi]))
                for s in range(n):
                    hk[s] = _mix64(base ^ np.uint64(buf[s]))
                scratch[:n] = hk[:n]
                threshold = _kth_smallest(scratch, n, max_nn - 1)
                c = 0
                for s in range(n):
                    if hk[s] <= threshold and c < max_nn:
                        out_idx[qi, c] = buf[s]
                        c += 1
                out_cnt[qi] = c


def radius_neighbours(
    points: np.ndarray,
    queries: np.ndarray,
    radius: float,
    max_nn: int,
    seed: int = 0,
    index_offset: int | np.ndarray = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """All points within ``radius`` of each query, capped at ``max_nn`` per query.

    When a query has more than ``max_nn`` neighbours a seeded pseudo-random subset of
    ``max_nn`` is kept (the reference's random subset), deterministic for ``seed`` and
    independent of thread count. The subset of query ``i`` is drawn as that of query
    ``i + index_offset``, so queries searched in several calls get the subsets one call
    would give; an array ``index_offset`` (one int per query) draws query ``i``'s as that
    of query ``index_offset[i]`` (some rows of a larger query set, searched alone).

    Returns ``(index (Q, max_nn) int64, padded with -1; count (Q,) int64)``.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    queries = np.ascontiguousarray(queries, dtype=np.float64)
    if radius <= 0 or max_nn <= 0:
        raise ValueError("radius and max_nn must be positive")
    nq = len(queries)
    out_idx = np.full((nq, max_nn), -1, dtype=np.int64)
    out_cnt = np.zeros(nq, dtype=np.int64)
    if len(points) == 0 or nq == 0:
        return out_idx, out_cnt
    cell = np.floor(points / radius).astype(np.int64)
    lo = cell.min(axis=0)
    cell -= lo
    dims = cell.max(axis=0) + 1
    flat = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    keys, start, count, order = _build_cell_index(flat)
    # queries grouped by their cell: the 27 cells around it are gathered once per group
    qcell = np.floor(queries / radius).astype(np.int64) - lo
    near = np.all((qcell >= -1) & (qcell <= dims), axis=1)  # other queries have no point cell beside theirs
    sel = np.flatnonzero(near)
    grid = dims + 2
    shifted = qcell[sel] + 1
    qkey = (shifted[:, 0] * grid[1] + shifted[:, 1]) * grid[2] + shifted[:, 2]
    by_cell = np.argsort(qkey, kind="stable")
    qorder = np.ascontiguousarray(sel[by_cell])
    sorted_keys = qkey[by_cell]
    gstart = np.zeros(1, np.int64)
    if len(sorted_keys):
        gstart = np.concatenate([[0], np.flatnonzero(np.diff(sorted_keys)) + 1, [len(sorted_keys)]]).astype(np.int64)
    if np.ndim(index_offset) == 0:
        query_ids = np.arange(nq, dtype=np.int64) + int(index_offset)
    else:
        query_ids = np.ascontiguousarray(index_offset, dtype=np.int64)
        if query_ids.shape != (nq,):
            raise ValueError(f"index_offset: {query_ids.shape} ids for {nq} queries")
    _radius_search(points, queries, float(radius), int(max_nn), int(seed) & 0x7FFFFFFFFFFFFFFF, query_ids,
                   dims, keys, start, count, order, qcell, gstart, qorder, out_idx, out_cnt)
    return out_idx, out_cnt
