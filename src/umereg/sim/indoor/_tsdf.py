"""A small sparse TSDF volume (open-addressing hash of voxels) in ``numba``.

Integration works like InfiniTAM's: every valid depth pixel allocates the voxels its ray
crosses within ``trunc`` of the measured surface; then every allocated voxel is projected
into the frame and updated with the projective signed distance ``sdf = depth - z_voxel``
(positive in front of the surface), clipped to ``trunc`` (so free space seen through a
voxel carves it: flying pixels do not survive) and skipped when more than ``trunc`` behind
the surface; running mean, weight 1 per frame. ``V`` counts the frames that observed a
voxel. The surface is extracted as the
zero crossings of the averaged SDF between axis neighbours (both seen by at least
``min_views`` frames, neither truncated), linearly interpolated.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from umereg.sim.indoor._raycast import pixel_ray

EMPTY = np.int64(-1)
_OFF = 1 << 20


@nb.njit(cache=True, inline="always")
def _pack(ix, iy, iz):
    return ((np.int64(ix) + _OFF) << np.int64(42)) | ((np.int64(iy) + _OFF) << np.int64(21)) | (np.int64(iz) + _OFF)


@nb.njit(cache=True, inline="always")
def _slot(key, mask):
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    return np.int64((h >> np.uint64(17)) & np.uint64(mask))


@nb.njit(cache=True)
def _lookup(keys, key):
    mask = keys.shape[0] - 1
    i = _slot(key, mask)
    while True:
        k = keys[i]
        if k == key:
            return i
        if k == EMPTY:
            return -1
        i = (i + 1) & mask


@nb.njit(cache=True)
def allocate(keys, D, W, V, count, depth, us, vs, fx, fy, cx, cy, R, t, voxel, trunc):
    """Allocate the voxels each valid pixel's ray crosses within ``trunc`` of its measured
    surface (camera -> volume ``R``, ``t``). Returns the new number of used slots (the
    caller keeps the load factor low)."""
    h, w = depth.shape
    mask = keys.shape[0] - 1
    inv = 1.0 / voxel
    step = 0.5 * voxel
    for i in range(h):
        yc = (vs[i] - cy) / fy
        for j in range(w):
            z = depth[i, j]
            if z <= 0.0:
                continue
            xc = (us[j] - cx) / fx
            dx, dy, dz, nrm = pixel_ray(R, xc, yc)
            r = z * nrm
            last = EMPTY
            tt = r - trunc
            while tt <= r + trunc:
                key = _pack(int(math.floor((t[0] + tt * dx) * inv)), int(math.floor((t[1] + tt * dy) * inv)),
                            int(math.floor((t[2] + tt * dz) * inv)))
                tt += step
                if key == last:
                    continue
                last = key
                s = _slot(key, mask)
                while True:
                    k = keys[s]
                    if k == key:
                        break
                    if k == EMPTY:
                        keys[s] = key
                        D[s] = 0.0
                        W[s] = 0.0
                        V[s] = 0
                        count += 1
                        break
                    s = (s + 1) & mask
    return count


@nb.njit(cache=True, parallel=True)
def update(keys, D, W, V, depth, fx, fy, cx, cy, R, t, voxel, trunc):
    """Projective update of every allocated voxel (volume -> camera ``R``, ``t``;
    intrinsics of the sampled depth image): ``sdf = depth - z_voxel`` clipped to
    ``trunc`` (free space in front of the surface is carved), skipped behind ``-trunc``."""
    h, w = depth.shape
    for s in nb.prange(keys.shape[0]):
        key = keys[s]
        if key == EMPTY:
            continue
        x = ((np.int64((key >> np.int64(42)) & np.int64(0x1FFFFF)) - _OFF) + 0.5) * voxel
        y = ((np.int64((key >> np.int64(21)) & np.int64(0x1FFFFF)) - _OFF) + 0.5) * voxel
        z = ((np.int64(key & np.int64(0x1FFFFF)) - _OFF) + 0.5) * voxel
        pz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
        if pz <= 0.05:
            continue
        px = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
        py = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
        u = int(math.floor(fx * px / pz + cx + 0.5))
        v = int(math.floor(fy * py / pz + cy + 0.5))
        if u < 0 or u >= w or v < 0 or v >= h:
            continue
        d = depth[v, u]
        if d <= 0.0:
            continue
        sdf = d - pz
        if sdf < -trunc:
            continue
        if sdf > trunc:
            sdf = trunc
        D[s] = (D[s] * W[s] + sdf) / (W[s] + 1.0)
        W[s] += 1.0
        V[s] += 1


@nb.njit(cache=True)
def rehash(keys, D, W, V, new_cap):
    """The table re-inserted into one of ``new_cap`` (a power of two) slots."""
    k2 = np.full(new_cap, EMPTY, dtype=np.int64)
    D2 = np.zeros(new_cap, dtype=np.float32)
    W2 = np.zeros(new_cap, dtype=np.float32)
    V2 = np.zeros(new_cap, dtype=np.int32)
    mask = new_cap - 1
    for i in range(keys.shape[0]):
        key = keys[i]
        if key == EMPTY:
            continue
        s = _slot(key, mask)
        while k2[s] != EMPTY:
            s = (s + 1) & mask
        k2[s] = key
        D2[s] = D[i]
        W2[s] = W[i]
        V2[s] = V[i]
    return k2, D2, W2, V2


@nb.njit(cache=True)
def extract(keys, D, V, voxel, trunc, min_views):
    """Zero-crossing surface points (M, 3) and the smaller view count of the two voxels."""
    lim = 0.999 * trunc
    n_out = 0
    for pass_ in range(2):
        if pass_ == 1:
            pts = np.empty((n_out, 3))
            views = np.empty(n_out, dtype=np.int32)
            n_out = 0
        for s in range(keys.shape[0]):
            key = keys[s]
            if key == EMPTY or V[s] < min_views:
                continue
            d0 = D[s]
            if abs(d0) >= lim:
                continue
            ix = np.int64((key >> np.int64(42)) & np.int64(0x1FFFFF)) - _OFF
            iy = np.int64((key >> np.int64(21)) & np.int64(0x1FFFFF)) - _OFF
            iz = np.int64(key & np.int64(0x1FFFFF)) - _OFF
            for a in range(3):
                nk = _pack(ix + (a == 0), iy + (a == 1), iz + (a == 2))
                s2 = _lookup(keys, nk)
                if s2 < 0 or V[s2] < min_views:
                    continue
                d1 = D[s2]
                if abs(d1) >= lim or (d0 >= 0.0) == (d1 >= 0.0):
                    continue
                if pass_ == 1:
                    f = d0 / (d0 - d1)
                    pts[n_out, 0] = (ix + 0.5 + (f if a == 0 else 0.0)) * voxel
                    pts[n_out, 1] = (iy + 0.5 + (f if a == 1 else 0.0)) * voxel
                    pts[n_out, 2] = (iz + 0.5 + (f if a == 2 else 0.0)) * voxel
                    views[n_out] = min(V[s], V[s2])
                n_out += 1
    return pts, views


class TSDFVolume:
    """Sparse TSDF volume of ``voxel`` m voxels with truncation ``trunc`` m."""

    def __init__(self, voxel: float = 0.015, trunc: float = 0.045, capacity: int = 1 << 21):
        self.voxel = float(voxel)
        self.trunc = float(trunc)
        cap = 1 << int(math.ceil(math.log2(max(capacity, 1024))))
        self.keys = np.full(cap, EMPTY, dtype=np.int64)
        self.D = np.zeros(cap, dtype=np.float32)
        self.W = np.zeros(cap, dtype=np.float32)
        self.V = np.zeros(cap, dtype=np.int32)
        self.count = 0
        self.frames = 0

    def integrate(self, depth, us, vs, fx, fy, cx, cy, T_volume_camera, stride: int = 1) -> None:
        """Integrate a depth image whose pixel ``(i, j)`` is full-image pixel ``(vs[i], us[j])``
        (intrinsics ``fx, fy, cx, cy`` of the full image, ``us = j * stride``)."""
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        n_valid = int(np.count_nonzero(depth > 0))
        worst = n_valid * (int(2 * self.trunc / (0.5 * self.voxel)) + 2)
        grow_to = len(self.keys)
        while self.count + worst > 0.8 * grow_to:  # never full: at most `worst` new voxels per frame
            grow_to *= 2
        if grow_to != len(self.keys):
            self.keys, self.D, self.W, self.V = rehash(self.keys, self.D, self.W, self.V, grow_to)
        T = np.asarray(T_volume_camera, dtype=np.float64)
        self.count = allocate(self.keys, self.D, self.W, self.V, self.count, depth, us, vs, fx, fy, cx, cy,
                              np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), self.voxel,
                              self.trunc)
        Ti = np.linalg.inv(T)
        s = float(stride)
        update(self.keys, self.D, self.W, self.V, depth, fx / s, fy / s, cx / s, cy / s,
               np.ascontiguousarray(Ti[:3, :3]), np.ascontiguousarray(Ti[:3, 3]), self.voxel, self.trunc)
        self.frames += 1

    def extract(self, min_views: int = 1):
        """Zero-crossing points (M, 3) in the volume frame and their view counts (M,)."""
        return extract(self.keys, self.D, self.V, self.voxel, self.trunc, int(min_views))
