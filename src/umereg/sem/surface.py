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


@nb.njit(cache=True)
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


@nb.njit(cache=True)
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


@nb.njit(cache=True)
def _hs_items(table, count):
    out = np.empty(count, np.int64)
    m = 0
    for i in range(table.shape[0]):
        if table[i] != -1:
            out[m] = table[i]
            m += 1
    return out[:m]


@nb.njit(cache=True)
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


@nb.njit(cache=True)
def _insert_points(table, mask, P, inv_rho, bx, by, bz):
    c = 0
    for i in range(P.shape[0]):
        c += _hs_insert(table, _key3(P[i, 0], P[i, 1], P[i, 2], inv_rho, bx, by, bz), mask)
    return c


@nb.njit(cache=True)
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


@nb.njit(cache=True)
def _mls_project(C, raw, nbr, cnt, h, max_offset, planarity, min_nn):
    """Project candidate centres C onto the local weighted plane of their raw neighbours.

    Returns (projected (Q, 3), ok (Q,)): ok when the neighbourhood has >= min_nn points, is
    planar (smallest eigenvalue share <= planarity) and the projection lies within
    max_offset * h of the weighted centroid along the plane (not past the data's edge).
    """
    q = C.shape[0]
    out = np.empty((q, 3))
    ok = np.zeros(q, np.bool_)
    inv2s2 = 1.0 / (2.0 * (0.5 * h) ** 2)
    for i in range(q):
        m = cnt[i]
        if m < min_nn:
            continue
        wsum = 0.0
        cx = cy = cz = 0.0
        for k in range(m):
            p = nbr[i, k]
            dx = raw[p, 0] - C[i, 0]
            dy = raw[p, 1] - C[i, 1]
            dz = raw[p, 2] - C[i, 2]
            w = np.exp(-(dx * dx + dy * dy + dz * dz) * inv2s2)
            wsum += w
            cx += w * raw[p, 0]
            cy += w * raw[p, 1]
            cz += w * raw[p, 2]
        if wsum <= 1e-12:
            continue
        cx /= wsum
        cy /= wsum
        cz /= wsum
        M = np.zeros((3, 3))
        for k in range(m):
            p = nbr[i, k]
            dx = raw[p, 0] - C[i, 0]
            dy = raw[p, 1] - C[i, 1]
            dz = raw[p, 2] - C[i, 2]
            w = np.exp(-(dx * dx + dy * dy + dz * dz) * inv2s2)
            ex = raw[p, 0] - cx
            ey = raw[p, 1] - cy
            ez = raw[p, 2] - cz
            M[0, 0] += w * ex * ex
            M[0, 1] += w * ex * ey
            M[0, 2] += w * ex * ez
            M[1, 1] += w * ey * ey
            M[1, 2] += w * ey * ez
            M[2, 2] += w * ez * ez
        M[1, 0] = M[0, 1]
        M[2, 0] = M[0, 2]
        M[2, 1] = M[1, 2]
        evals, evecs = np.linalg.eigh(M)
        tr = evals[0] + evals[1] + evals[2]
        if tr <= 0 or evals[0] / tr > planarity:
            continue
        nx, ny, nz = evecs[0, 0], evecs[1, 0], evecs[2, 0]
        d = (C[i, 0] - cx) * nx + (C[i, 1] - cy) * ny + (C[i, 2] - cz) * nz
        px = C[i, 0] - d * nx
        py = C[i, 1] - d * ny
        pz = C[i, 2] - d * nz
        off = np.sqrt((px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2)
        if off > max_offset * h:
            continue
        out[i, 0] = px
        out[i, 1] = py
        out[i, 2] = pz
        ok[i] = True
    return out, ok


def _neighbour_candidates(keys: np.ndarray) -> np.ndarray:
    """Keys of the 26-neighbours of the given voxel keys that are not among them."""
    m = LIM - 1
    k = np.stack([(keys >> (2 * BITS)) & m, (keys >> BITS) & m, keys & m], axis=1)
    off = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)])
    nk = (k[:, None, :] + off[None, :, :]).reshape(-1, 3)
    nk = nk[np.all((nk >= 0) & (nk < LIM), axis=1)]
    flat = (nk[:, 0] << (2 * BITS)) | (nk[:, 1] << BITS) | nk[:, 2]
    flat = np.unique(flat)
    return flat[~np.isin(flat, keys, assume_unique=True)]


def mls_equalize(points: np.ndarray, config) -> np.ndarray:
    """MLS SEM of an unorganised cloud: raw voxels plus the empty neighbour voxels whose
    centre projects onto the local surface (holes of about a voxel are filled; nothing is
    added beyond the data's boundary or farther than ``mls_radius_rho * rho`` from it)."""
    from umereg.geometry import radius_neighbours, voxel_downsample

    rho = config.voxel_size
    h = config.mls_radius_rho * rho
    points = np.ascontiguousarray(points, dtype=np.float64)
    grid = VoxelGrid(points, rho)
    occupied = np.unique(grid.keys_of(points))
    # the plane fits use a thinned copy (at most ~ one point per (rho/4)^3) for speed
    fit_pts, _ = voxel_downsample(points, rho / 4.0)
    cand = _neighbour_candidates(occupied)
    m = LIM - 1
    ck = np.stack([(cand >> (2 * BITS)) & m, (cand >> BITS) & m, cand & m], axis=1) + grid.base
    centres = (ck.astype(np.float64) + 0.5) * rho
    nbr, cnt = radius_neighbours(fit_pts, centres, h, 64, seed=0)
    proj, ok = _mls_project(centres, fit_pts, nbr, cnt, h, float(config.mls_max_offset),
                            float(config.mls_planarity), 6)
    new_keys = grid.keys_of(proj[ok]) if ok.any() else np.zeros(0, np.int64)
    return grid.centres(np.union1d(occupied, new_keys))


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
