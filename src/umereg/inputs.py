"""Turn whatever the user passed as a cloud into a clean (N, 3) float64 array.

``as_points`` accepts a file path, a numpy array (or anything array-like, e.g. a list
of rows), a :class:`umereg.io.PointCloudData` or an Open3D point cloud (legacy
``open3d.geometry.PointCloud`` or tensor ``open3d.t.geometry.PointCloud``, detected by
duck typing so Open3D is never imported here). Rows with NaN/Inf coordinates are
dropped with a ``UserWarning``; nothing else is filtered (minimum point counts and
degenerate geometry are checked by the pipeline).
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import numpy as np

from umereg.errors import InputError
from umereg.io import PointCloudData, read_cloud

__all__ = ["as_points"]


def _is_open3d(obj: Any) -> bool:
    module = type(obj).__module__ or ""
    return module.startswith("open3d") and (hasattr(obj, "points") or hasattr(obj, "point"))


def _open3d_points(obj: Any, label: str) -> Any:
    if hasattr(obj, "points"):  # legacy open3d.geometry.PointCloud
        return np.asarray(obj.points)
    try:  # tensor open3d.t.geometry.PointCloud
        positions = obj.point.positions
    except (AttributeError, KeyError) as exc:
        raise InputError(f"{label}: Open3D tensor point cloud has no 'positions'") from exc
    return positions.cpu().numpy() if hasattr(positions, "cpu") else np.asarray(positions)


def as_points(obj: Any, *, name: str = "cloud") -> np.ndarray:
    """Return ``obj`` as a C-contiguous (N, 3) float64 array of finite xyz rows.

    ``name`` labels messages ("source" gives "source cloud is empty"). Extra columns
    beyond the third are dropped. Raises :class:`InputError` for non-numeric input,
    a wrong shape or fewer than 3 columns, and for a cloud that is empty or has no
    finite rows; warns (``UserWarning``) when some rows are NaN/Inf and drops them.
    """
    label = name if name.endswith("cloud") else f"{name} cloud"
    if isinstance(obj, (str, os.PathLike)):
        data = read_cloud(obj)
        label = f"{label} ({data.path})"
        raw: Any = data.points
    elif isinstance(obj, PointCloudData):
        raw = obj.points
        if obj.path is not None:
            label = f"{label} ({obj.path})"
    elif _is_open3d(obj):
        raw = _open3d_points(obj, label)
    elif isinstance(obj, (bytes, bytearray, memoryview)):
        raise InputError(f"{label} must be an (N, 3) array, a path or a point cloud, got bytes")
    elif obj is None:
        raise InputError(f"{label} is None: pass an (N, 3) array, a path or a point cloud")
    else:
        raw = obj

    try:
        arr = np.asarray(raw)
    except (TypeError, ValueError) as exc:  # ragged nested lists and the like
        raise InputError(
            f"{label} is not a numeric (N, 3) array ({' '.join(str(exc).split())})"
        ) from exc
    if arr.dtype == object:
        try:
            arr = arr.astype(np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{label} is not numeric (holds non-number objects)") from exc
    if arr.dtype.kind not in "iuf":
        raise InputError(f"{label} is not numeric (dtype {arr.dtype})")
    if arr.size == 0:
        raise InputError(f"{label} is empty")
    if arr.ndim != 2:
        raise InputError(f"{label} must be a 2-D (N, 3) array of xyz rows, got shape {arr.shape}")
    if arr.shape[1] < 3:
        raise InputError(
            f"{label} has {arr.shape[1]} column{'s' if arr.shape[1] != 1 else ''}; "
            "need at least 3 (x, y, z)"
        )

    xyz = np.array(arr[:, :3], dtype=np.float64, order="C", copy=True)
    n = xyz.shape[0]
    finite = np.isfinite(xyz).all(axis=1)
    n_bad = n - int(np.count_nonzero(finite))
    if n_bad == n:
        raise InputError(f"{label} has no finite points (all {n} rows are NaN/Inf)")
    if n_bad:
        warnings.warn(
            f"{label}: dropped {n_bad} of {n} rows with NaN/Inf coordinates",
            UserWarning,
            stacklevel=2,
        )
        xyz = np.ascontiguousarray(xyz[finite])
    return xyz
