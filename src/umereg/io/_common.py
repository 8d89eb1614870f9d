"""Helpers shared by the readers of :mod:`umereg.io`: the :class:`PointCloudData`
container, error construction (:func:`_err`, :func:`_one_line`), column handling
(:func:`_native`, :func:`_split_columns`, :func:`_group_attributes`,
:func:`_array_columns`) and small file checks used by more than one format.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from umereg.errors import InputError

_LAS_HINT = "pip install 'umereg[las]'"
_MAX_MSG = 240  # longest quoted library message kept in an error
_TOKEN_SPLIT = re.compile(r"[,;\s]+")  # numbers in text clouds and transform files


# --------------------------------------------------------------------------- data


@dataclass
class PointCloudData:
    """A point cloud as read from a file.

    ``points`` is (N, 3) float64 in the file's own units and frame (metres for every
    supported sensor format), exactly as stored. ``attributes`` holds per-point extras,
    each with first dimension N (e.g. ``"intensity"`` (N,), ``"normals"`` (N, 3)).
    """

    points: np.ndarray
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    path: Path | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must be an (N, 3) array, got shape {pts.shape}")
        self.points = np.ascontiguousarray(pts, dtype=np.float64)
        n = self.points.shape[0]
        attrs: dict[str, np.ndarray] = {}
        for key, value in dict(self.attributes).items():
            arr = np.asarray(value)
            if arr.ndim == 0 or arr.shape[0] != n:
                raise InputError(
                    f"attribute {key!r} has shape {arr.shape}, expected first dimension {n}"
                )
            attrs[str(key)] = arr
        self.attributes = attrs
        if self.path is not None and not isinstance(self.path, Path):
            self.path = Path(self.path)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def select(self, index: Any) -> PointCloudData:
        """A new cloud with the rows picked by ``index`` (boolean mask or indices),
        applied to ``points`` and every attribute alike."""
        idx = np.asarray(index)
        return PointCloudData(
            self.points[idx],
            {k: v[idx] for k, v in self.attributes.items()},
            self.path,
        )


# ------------------------------------------------------------------------ helpers


def _err(path: Path | str, message: str) -> InputError:
    return InputError(f"{path}: {message}")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if len(text) > _MAX_MSG:
        text = text[: _MAX_MSG - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _as_path(path: Any, what: str = "path") -> Path:
    if isinstance(path, Path):
        return path
    if isinstance(path, (str, os.PathLike)):
        return Path(os.fspath(path))
    raise InputError(f"{what} must be a str or os.PathLike, got {type(path).__name__}")


# Per-point columns whose names are merged into one (N, k) attribute.
_GROUPS: dict[str, tuple[tuple[str, ...], ...]] = {
    "normals": (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z")),
    "rgb": (
        ("red", "green", "blue"),
        ("r", "g", "b"),
        ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ),
}


def _native(arr: np.ndarray) -> np.ndarray:
    """A contiguous, owned, native-byte-order copy of ``arr``."""
    arr = np.asarray(arr)
    if arr.dtype.byteorder not in ("=", "|"):
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return np.array(arr, copy=True, order="C")


def _split_columns(
    path: Path, columns: dict[str, np.ndarray], kind: str
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Split named per-point columns into (N,3) float64 xyz and normalised attributes."""
    lower = {name.lower(): name for name in columns}
    missing = [c for c in ("x", "y", "z") if c not in lower]
    if missing:
        raise _err(
            path,
            f"{kind} has no {'/'.join(missing)} field(s) (fields: {', '.join(columns) or 'none'})",
        )
    xyz_names = [lower[c] for c in ("x", "y", "z")]
    points = np.empty((len(columns[xyz_names[0]]), 3), dtype=np.float64)
    for j, name in enumerate(xyz_names):
        points[:, j] = columns[name]
    rest = {k: v for k, v in columns.items() if k not in xyz_names}
    return points, _group_attributes(rest)


def _group_attributes(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    used: set[str] = set()
    lower = {name.lower(): name for name in columns}
    for target, variants in _GROUPS.items():
        if target in lower:  # already provided as one column block
            continue
        for names in variants:
            if all(n in lower for n in names):
                parts = [columns[lower[n]] for n in names]
                if all(p.ndim == 1 for p in parts):
                    dtype = np.result_type(*parts)
                    out[target] = np.stack(parts, axis=1).astype(dtype, copy=False)
                    used.update(lower[n] for n in names)
                    break
    for name, value in columns.items():
        if name not in used:
            out[name] = value
    return out


def _check_plausible_float_scan(path: Path, points: np.ndarray, layout: str) -> None:
    """Reject raw float files that decode to garbage: no real scan has coordinates
    beyond 1e8 m, while random bytes read as float32 put most rows out there."""
    if points.shape[0] == 0:
        return
    with np.errstate(invalid="ignore"):
        huge = np.abs(points) > 1e8
    bad = int(np.count_nonzero(huge.any(axis=1)))
    if bad > max(10, 0.01 * points.shape[0]):
        raise _err(
            path,
            f"does not look like a {layout} scan: {bad} of {points.shape[0]} points have "
            "coordinates beyond 1e8 m (wrong format or corrupt file)",
        )


def _check_feature_file(path: Path, size: int) -> None:
    """Open3D feature dumps (int32 dim, int32 n, then n x dim floats) are not clouds."""
    if size < 8:
        return
    with open(path, "rb") as fh:
        head = np.frombuffer(fh.read(8), dtype="<i4")
    dim, n = int(head[0]), int(head[1])
    if 0 < dim <= 4096 and n >= 0 and size - 8 in (dim * n * 8, dim * n * 4):
        raise _err(
            path,
            f"is a feature file (int32 dim={dim}, int32 n={n}, then {n} x {dim} floats, "
            "e.g. Open3D FPFH), not a point cloud",
        )


_MAX_COLUMNS = 10_000  # columns of a plain (N, k) array: x y z and attributes


def _array_columns(path: Path, arr: np.ndarray, what: str):
    """(points, attributes) from a numeric (N, >=3) array or a structured array."""
    if arr.dtype.names:
        if arr.ndim != 1:
            raise _err(path, f"{what} is a structured array of shape {arr.shape}, expected 1-D")
        for name in arr.dtype.names:
            if name.lower() in ("x", "y", "z"):
                ft = arr.dtype.fields[name][0]
                if ft.kind not in "biuf" or ft.shape:
                    raise _err(path, f"{what}: field {name!r} has dtype {ft}, expected one number per point")
        columns = {}
        for name in arr.dtype.names:
            col = np.asarray(arr[name])
            if col.ndim == 1 or (col.ndim == 2 and col.shape[0] == arr.shape[0]):
                columns[name] = _native(col)
        return _split_columns(path, columns, what)
    if arr.dtype.kind not in "biuf":
        raise _err(path, f"{what} has non-numeric dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise _err(path, f"{what} has shape {arr.shape}, expected (N, 3) or (N, >3) with x y z first")
    if arr.shape[1] > _MAX_COLUMNS:
        raise _err(path, f"{what} has shape {arr.shape}: more than {_MAX_COLUMNS} columns is not a point cloud")
    points = arr[:, :3].astype(np.float64)
    attrs = {f"col{j}": _native(arr[:, j]) for j in range(3, arr.shape[1])} if len(arr) else {}
    return points, attrs


def _check_magic(path: Path, magic: bytes, what: str) -> None:
    with open(path, "rb") as fh:
        head = fh.read(len(magic))
    if head != magic:
        raise _err(path, f"not a valid {what} file (missing the {what} signature)")
