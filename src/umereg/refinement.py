"""ICP refinement of the selected hypothesis (method.md §1.9).

Point-to-point ICP as the reference (max correspondence 0.2 m, up to 200 iterations, on
the raw scans voxelised at 0.3 m), through small_gicp's C++ implementation. By default two
wider stages (1.5 m, then 0.6 m) run first, so that a hypothesis a few degrees / metres
off still converges; ``coarse_correspondences=()`` gives the reference's single stage.
"""

from __future__ import annotations

import numpy as np
import small_gicp

from umereg.config import RefinementConfig
from umereg.geometry import KDTree, transform_points, voxel_downsample


def refine(
    source_points: np.ndarray,
    target_points: np.ndarray,
    T_target_source_init: np.ndarray,
    config: RefinementConfig,
    n_threads: int = 1,
) -> np.ndarray:
    """Refined 4x4 ``T_target_source`` (the initial one when ``config.method == 'none'``)."""
    T0 = np.asarray(T_target_source_init, dtype=np.float64)
    if config.method == "none":
        return T0.copy()
    src, _ = voxel_downsample(source_points, config.voxel_size)
    tgt, _ = voxel_downsample(target_points, config.voxel_size)
    tgt = np.ascontiguousarray(tgt, dtype=np.float64)
    src = np.ascontiguousarray(src, dtype=np.float64)
    T = T0.copy()
    stages = [d for d in config.coarse_correspondences if d > config.max_correspondence]
    for distance in [*stages, config.max_correspondence]:
        result = small_gicp.align(
            tgt,
            src,
            T,
            registration_type="ICP",
            downsampling_resolution=config.voxel_size,
            max_correspondence_distance=distance,
            max_iterations=config.max_iterations,
            num_threads=max(1, n_threads),
        )
        T_new = np.asarray(result.T_target_source, dtype=np.float64)
        if np.all(np.isfinite(T_new)):
            T = T_new
    return T


def fitness(source_points: np.ndarray, target_points: np.ndarray, T_target_source: np.ndarray, voxel: float, max_distance: float) -> float:
    """Share of voxelised source points with a target point within ``max_distance`` after T."""
    src, _ = voxel_downsample(source_points, voxel)
    tgt, _ = voxel_downsample(target_points, voxel)
    d, _ = KDTree(tgt).nearest(transform_points(T_target_source, src))
    return float(np.mean(d <= max_distance))
