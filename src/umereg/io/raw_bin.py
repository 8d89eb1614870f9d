"""Raw float32 scans: KITTI Velodyne ``.bin`` (N x 4) and nuScenes ``.pcd.bin`` (N x 5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umereg.io._common import _check_feature_file, _check_plausible_float_scan, _err


def _read_raw_float(path: Path, ncols: int, names: tuple[str, ...], layout: str):
    size = path.stat().st_size
    _check_feature_file(path, size)
    row = 4 * ncols
    if size % row:
        raise _err(
            path,
            f"{layout} file must hold float32 N x {ncols} ({row} bytes per point), but its "
            f"size {size} bytes is not a multiple of {row}: truncated or not a {layout} file",
        )
    data = np.fromfile(path, dtype="<f4").reshape(-1, ncols)
    with np.errstate(invalid="ignore"):  # signalling NaNs in a corrupt file
        points = data[:, :3].astype(np.float64)
    _check_plausible_float_scan(path, points, layout)
    attrs = {name: np.ascontiguousarray(data[:, 3 + i]) for i, name in enumerate(names)}
    return points, attrs


def _read_kitti_bin(path: Path):
    return _read_raw_float(path, 4, ("intensity",), "KITTI .bin")


def _read_nuscenes_bin(path: Path):
    return _read_raw_float(path, 5, ("intensity", "ring"), "nuScenes .pcd.bin")
