"""ICP refinement of the selected hypothesis (method.md §1.9).

Point-to-point ICP as the reference (max correspondence 0.2 m, up to 200 iterations, on
the raw scans voxelised at 0.3 m), through small_gicp's C++ implementation. By default two
wider stages (1.5 m, then 0.6 m) run first, so that a hypothesis a few degrees / metres
off still converges; ``coarse_correspondences=()`` gives the reference's single stage.

Each cloud is voxelised and gets its kd-tree once (:func:`prepare_icp`); every stage, the
alignment statistics and every pair the cloud takes part in reuse them. With
``coarse_voxel_factor`` > 1 the wider stages move the source voxelised that many times
coarser (built once per cloud on first use): on KITTI scans that halves their cost (19 k ->
5 k points at 0.6 m), but on one tilted held-out pair the final 0.2 m stage then started
from a worse basin (1.6 deg instead of 0.6 deg), so the default is 1 (off).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import small_gicp

from umereg.config import RefinementConfig
from umereg.geometry import transform_points, voxel_downsample


@dataclass
class IcpCloud:
    """A cloud voxelised for ICP, with its small_gicp point cloud and kd-tree."""

    points: np.ndarray  # (n, 3) float64, the voxelised points
    cloud: small_gicp.PointCloud
    tree: small_gicp.KdTree
    _coarser: dict = field(default_factory=dict, repr=False)  # voxel size -> small_gicp.PointCloud
    _covariances: dict = field(default_factory=dict, repr=False)  # (voxel size, k) -> the cloud with covariances
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def coarser(self, voxel_size: float) -> small_gicp.PointCloud:
        """The points voxelised again at ``voxel_size`` (a source for the wide stages), cached;
        ``voxel_size`` <= 0 gives the cloud itself."""
        if voxel_size <= 0:
            return self.cloud
        c = self._coarser.get(voxel_size)
        if c is None:  # two threads may both build it: same result, last one kept
            pts, _ = voxel_downsample(self.points, voxel_size)
            c = self._coarser[voxel_size] = small_gicp.PointCloud(np.ascontiguousarray(pts, dtype=np.float64))
        return c

    def with_covariances(self, voxel_size: float, num_neighbors: int, n_threads: int = 1) -> small_gicp.PointCloud:
        """The cloud (``voxel_size`` <= 0) or its coarser copy with per-point covariances for
        GICP, from each point's ``num_neighbors`` nearest neighbours in that cloud; estimated
        once and cached (a separate small_gicp cloud: the plain one stays as it is)."""
        key = (float(max(voxel_size, 0.0)), int(num_neighbors))
        with self._lock:  # batch workers may share a cloud: estimate once
            c = self._covariances.get(key)
            if c is None:  # the plain cloud's points (and, at full resolution, its kd-tree) reused
                pts = np.asarray(self.coarser(voxel_size).points())[:, :3] if voxel_size > 0 else self.points
                c = small_gicp.PointCloud(np.ascontiguousarray(pts, dtype=np.float64))
                tree = self.tree if voxel_size <= 0 else small_gicp.KdTree(c, num_threads=max(1, n_threads))
                small_gicp.estimate_covariances(c, tree, num_neighbors=int(num_neighbors),
                                                num_threads=max(1, n_threads))
                self._covariances[key] = c
        return c

    # small_gicp's objects cannot be pickled: send the points, re-index them on arrival
    def __getstate__(self) -> dict:
        return {"points": self.points}

    def __setstate__(self, state: dict) -> None:
        self.points = state["points"]
        self.cloud = small_gicp.PointCloud(self.points)
        self.tree = small_gicp.KdTree(self.cloud, num_threads=1)
        self._coarser = {}
        self._covariances = {}
        self._lock = threading.Lock()


def prepare_icp(points: np.ndarray, voxel_size: float, n_threads: int = 1) -> IcpCloud:
    """Voxelise ``points`` at ``voxel_size`` (first point per voxel) and index them."""
    vox, _ = voxel_downsample(points, voxel_size)
    vox = np.ascontiguousarray(vox, dtype=np.float64)
    cloud = small_gicp.PointCloud(vox)
    return IcpCloud(vox, cloud, small_gicp.KdTree(cloud, num_threads=max(1, n_threads)))


def refine_prepared(
    source: IcpCloud,
    target: IcpCloud,
    T_target_source_init: np.ndarray,
    config: RefinementConfig,
    n_threads: int = 1,
) -> np.ndarray:
    """Refined 4x4 ``T_target_source`` from prepared clouds (the initial one for ``method='none'``)."""
    T0 = np.asarray(T_target_source_init, dtype=np.float64)
    if config.method == "none":
        return T0.copy()
    T = T0.copy()
    stages = [d for d in config.coarse_correspondences if d > config.max_correspondence]
    coarse_voxel = config.voxel_size * config.coarse_voxel_factor if config.coarse_voxel_factor > 1.0 else 0.0
    gicp = config.method == "gicp"
    fixed = target.with_covariances(0.0, config.covariance_neighbors, n_threads) if gicp else target.cloud
    for i, distance in enumerate([*stages, config.max_correspondence]):
        voxel = coarse_voxel if i < len(stages) else 0.0
        if gicp:
            moving = source.with_covariances(voxel, config.covariance_neighbors, n_threads)
        else:
            moving = source.coarser(voxel)
        result = small_gicp.align(
            fixed,
            moving,
            target.tree,
            T,
            registration_type="GICP" if gicp else "ICP",
            max_correspondence_distance=distance,
            max_iterations=config.max_iterations,
            num_threads=max(1, n_threads),
        )
        T_new = np.asarray(result.T_target_source, dtype=np.float64)
        if np.all(np.isfinite(T_new)):
            T = T_new
    return T


def wide_icp(source: IcpCloud, target: IcpCloud, T_target_source_init: np.ndarray, voxel_size: float,
             distances: tuple[float, ...], max_iterations: int, n_threads: int = 1) -> np.ndarray:
    """A cheap coarse alignment: point-to-point ICP stages at ``distances`` (in order), the
    source voxelised at ``voxel_size``, ``max_iterations`` each (a stage that returns a
    non-finite transform is skipped). Brings a hypothesis a few metres off into the basin
    of :func:`refine_prepared`; it is not precise itself."""
    T = np.asarray(T_target_source_init, dtype=np.float64).copy()
    moving = source.coarser(voxel_size)
    for distance in distances:
        result = small_gicp.align(target.cloud, moving, target.tree, T, registration_type="ICP",
                                  max_correspondence_distance=float(distance), max_iterations=int(max_iterations),
                                  num_threads=max(1, n_threads))
        T_new = np.asarray(result.T_target_source, dtype=np.float64)
        if np.all(np.isfinite(T_new)):
            T = T_new
    return T


def alignment_stats(source: IcpCloud, target: IcpCloud, T_target_source: np.ndarray, radii: tuple[float, ...],
                    n_threads: int = 1) -> dict[str, float]:
    """How well the voxelised source lies on the target after T: the share of its points
    within each radius of a target point (``fitness@r``) and the RMS distance of those
    within the smallest radius (``inlier_rmse``)."""
    moved = np.ascontiguousarray(transform_points(T_target_source, source.points), dtype=np.float64)
    _, sq = target.tree.batch_nearest_neighbor_search(moved, num_threads=max(1, n_threads))
    d = np.sqrt(np.asarray(sq))
    out = {f"fitness@{r:g}": float(np.mean(d <= r)) for r in radii}
    inl = d[d <= min(radii)]
    out["inlier_rmse"] = float(np.sqrt(np.mean(inl**2))) if len(inl) else float("nan")
    return out
