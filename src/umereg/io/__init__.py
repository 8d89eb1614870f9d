"""Point-cloud and rigid-transform I/O.

Reading dispatches on the file suffix (case-insensitive, ``.pcd.bin`` is recognised
before ``.bin``)::

    cloud = read_cloud("scan.pcd")      # PointCloudData(points (N,3) float64, attributes, path)
    xyz = read_points("000000.bin")     # just the (N,3) float64 coordinates

Coordinates are returned exactly as stored, converted to float64 (no centring, no
filtering: NaN rows are kept; :func:`umereg.inputs.as_points` drops them). Per-point
extras land in ``attributes`` under normalised names: ``"normals"`` (N,3), ``"rgb"``
(N,3), ``"intensity"``, ``"ring"``, ... (see ``docs/io.md``).

Every failure a user can cause (missing file, unknown suffix, corrupt or truncated
file, wrong shape) raises :class:`umereg.errors.InputError` with a one-line message
that names the file and says what is wrong.

Layout: this package holds one reader module per format family, all sharing
``_common`` (:class:`PointCloudData`, error and column helpers):

- ``raw_bin``: KITTI ``.bin``, nuScenes ``.pcd.bin``
- ``pcd``: ``.pcd``
- ``ply``: ``.ply`` (reader and :func:`write_ply`)
- ``numpy_files``: ``.npy``, ``.npz``
- ``text``: ``.xyz``, ``.txt``, ``.csv``
- ``las``: ``.las``, ``.laz``
- ``transforms``: :func:`read_transform`, :func:`write_transform`

This module maps suffixes to readers (``_READERS``) and holds :func:`detect_format`,
:func:`read_cloud` and :func:`read_points`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np

from umereg.errors import InputError
from umereg.io._common import PointCloudData, _as_path, _err, _one_line
from umereg.io.las import _read_las
from umereg.io.numpy_files import _read_npy, _read_npz
from umereg.io.pcd import _read_pcd
from umereg.io.ply import _read_ply, write_ply
from umereg.io.raw_bin import _read_kitti_bin, _read_nuscenes_bin
from umereg.io.text import _read_text
from umereg.io.transforms import read_transform, write_transform

__all__ = [
    "SUPPORTED_FORMATS",
    "PointCloudData",
    "detect_format",
    "read_cloud",
    "read_points",
    "read_transform",
    "write_ply",
    "write_transform",
]

SUPPORTED_FORMATS: dict[str, str] = {
    ".bin": "KITTI Velodyne scan: raw float32 N x 4 (x y z intensity)",
    ".pcd.bin": "nuScenes lidar sweep: raw float32 N x 5 (x y z intensity ring)",
    ".pcd": "PCL point cloud (ascii, binary, binary_compressed)",
    ".ply": "Stanford PLY (ascii, binary little/big endian), vertex element",
    ".npy": "NumPy array N x >=3 (x y z first), or structured array with x/y/z fields",
    ".npz": "NumPy archive: array 'points' or 'xyz', or its only array",
    ".xyz": "text, whitespace/comma separated, >=3 columns (x y z ...)",
    ".txt": "text, whitespace/comma separated, >=3 columns (x y z ...)",
    ".csv": "text, comma separated, >=3 columns, optional header line",
    ".las": "ASPRS LAS (needs laspy: pip install 'umereg[las]')",
    ".laz": "compressed LAS (needs laspy + lazrs: pip install 'umereg[las]')",
}


def detect_format(path: str | os.PathLike) -> str:
    """The :data:`SUPPORTED_FORMATS` key for ``path`` from its suffix (case-insensitive).

    Raises :class:`InputError` for an unknown suffix and for Open3D feature files
    (``*.fpfh.bin``), which are not point clouds."""
    p = _as_path(path)
    name = p.name.lower()
    if name.endswith(".fpfh.bin"):
        raise _err(
            p,
            "is an Open3D FPFH feature file (.fpfh.bin: int32 dim, int32 n, float64 n x dim), "
            "not a point cloud",
        )
    if name.endswith(".pcd.bin"):
        return ".pcd.bin"
    suffix = p.suffix.lower()
    if suffix in SUPPORTED_FORMATS:
        return suffix
    shown = suffix or "(none)"
    raise _err(
        p,
        f"unknown point-cloud file extension {shown!r}; supported: "
        + ", ".join(SUPPORTED_FORMATS),
    )


_READERS: dict[str, Callable[[Path], tuple[np.ndarray, dict[str, np.ndarray]]]] = {
    ".bin": _read_kitti_bin,
    ".pcd.bin": _read_nuscenes_bin,
    ".pcd": _read_pcd,
    ".ply": _read_ply,
    ".npy": _read_npy,
    ".npz": _read_npz,
    ".xyz": _read_text,
    ".txt": _read_text,
    ".csv": _read_text,
    ".las": _read_las,
    ".laz": _read_las,
}


def read_cloud(path: str | os.PathLike) -> PointCloudData:
    """Read a point cloud file (format from the suffix, see :data:`SUPPORTED_FORMATS`).

    Returns :class:`PointCloudData` with (N, 3) float64 ``points`` exactly as stored.
    Raises :class:`InputError` for a missing, empty, unknown, corrupt or truncated file.
    """
    p = _as_path(path)
    if not p.exists():
        raise _err(p, "file not found")
    if p.is_dir():
        raise _err(p, "is a directory, not a point-cloud file")
    fmt = detect_format(p)
    try:
        size = p.stat().st_size
        if size == 0:
            raise _err(p, "file is empty (0 bytes)")
        points, attrs = _READERS[fmt](p)
    except (InputError, MemoryError, KeyboardInterrupt):
        raise
    except OSError as exc:
        raise _err(p, f"cannot read file ({exc.strerror or _one_line(exc)})") from exc
    except Exception as exc:  # any other parser failure is a bad file, not a crash
        raise _err(p, f"cannot parse as {fmt} ({_one_line(exc)})") from exc
    return PointCloudData(points, attrs, p)


def read_points(path: str | os.PathLike) -> np.ndarray:
    """Just the (N, 3) float64 coordinates of :func:`read_cloud`."""
    return read_cloud(path).points
