"""Occupied voxels of a point cloud (torch-free; shared by both forward engines and training)."""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["voxelize"]


def voxelize(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Occupied voxels of ``points`` (N, 3): ``coords = floor(p / voxel_size)``.

    Returns ``coords`` (V, 3) int32 (sorted lexicographically) and ``point_to_voxel`` (N,)
    int64 with ``coords[point_to_voxel[i]]`` the voxel of point ``i``.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {p.shape}")
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise InputError(f"voxel_size must be a positive number, got {voxel_size}")
    if p.shape[0] == 0:
        return np.zeros((0, 3), np.int32), np.zeros(0, np.int64)
    p = p.astype(np.float64, copy=False)
    if not np.isfinite(p).all():
        raise InputError("points contain NaN or infinite coordinates")
    q = np.floor(p / voxel_size)
    if np.abs(q).max() >= 2**30:
        raise InputError("voxel coordinates overflow int32: voxel_size too small for the extent")
    q = q.astype(np.int64)
    lo = q.min(0)
    c = q - lo
    span = c.max(0) + 1
    if int(span[0]) * int(span[1]) * int(span[2]) < 2**62:
        key = (c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]
        uk, inv = np.unique(key, return_inverse=True)
        z = uk % span[2]
        y = (uk // span[2]) % span[1]
        x = uk // (span[2] * span[1])
        coords = np.stack([x, y, z], 1) + lo
    else:  # pragma: no cover - absurd extents
        coords, inv = np.unique(q, axis=0, return_inverse=True)
    return coords.astype(np.int32), inv.reshape(-1).astype(np.int64)
