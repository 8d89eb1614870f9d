"""Interior test: how much of a cloud an answer puts inside the other cloud but on nothing.

Fused depth fragments (and maps) have no single sensor, so the free-space test of
``umereg.freespace`` cannot run on them. What remains is a weaker cue: a fragment of a room
was seen from inside the room, so the space within its convex hull is mostly space its
camera saw. A right answer lays the other fragment's points on this fragment's surfaces or
outside its hull; a room turned by 90 deg or 180 deg about the vertical lays furniture and
walls across the interior (docs/simulator_indoor.md). For a transform ``T_target_source``:

* ``share_source``: of the source points (voxelised at ``voxel_size``) that land inside the
  target's convex hull, the share farther than ``distance`` from every target point;
* ``share_target``: the same for the target points moved into the source by ``T^-1``.

Occlusions count as "unexplained" too (something one camera saw behind what hid it from the
other), so the share is a graded cue, not a test: ``umereg.verification`` weighs the exact
score by ``1 - max(share_source, share_target)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umereg.geometry import KDTree, transform_points, voxel_downsample

# scipy.spatial (the hull) is imported where it is used: it imports scipy.linalg, which the
# register command's start-up avoids (umereg.cli.startup) and outdoor registration never needs

__all__ = ["InteriorCloud", "prepare_interior", "unexplained_share", "interior_shares"]


@dataclass
class InteriorCloud:
    """A cloud voxelised for the interior test, with its convex hull and kd-tree."""

    points: np.ndarray  # (n, 3) float64
    planes: np.ndarray | None  # (f, 4) the hull's facets, n.x + d <= 0 inside; None: the points span no volume
    tree: KDTree

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(m,) bool: which ``points`` lie inside the convex hull (on it counts as inside)."""
        if self.planes is None:
            return np.zeros(len(points), bool)
        out = np.ones(len(points), bool)
        for a in range(0, len(self.planes), 256):  # facets in blocks: memory stays (m, 256)
            q = self.planes[a:a + 256]
            out &= np.all(points @ q[:, :3].T + q[:, 3] <= 1e-9, axis=1)
        return out


def prepare_interior(points: np.ndarray, voxel_size: float) -> InteriorCloud:
    """Voxelise ``points`` at ``voxel_size`` and build their hull and kd-tree once."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.ascontiguousarray(voxel_downsample(np.asarray(points, dtype=np.float64)[:, :3], voxel_size)[0])
    try:
        planes = ConvexHull(pts).equations if len(pts) >= 4 else None
    except QhullError:  # flat or degenerate: no interior
        planes = None
    return InteriorCloud(pts, planes, KDTree(pts, n_threads=1))


def unexplained_share(moved: np.ndarray, other: InteriorCloud, distance: float) -> float:
    """Of the points ``moved`` (already in ``other``'s frame) inside ``other``'s hull, the
    share farther than ``distance`` from all of ``other``'s points (0 when none is inside)."""
    if len(moved) == 0:
        return 0.0
    inside = other.inside(moved)
    if not inside.any():
        return 0.0
    d, _ = other.tree.nearest(np.ascontiguousarray(moved[inside]))
    return float(np.mean(d > distance))


def interior_shares(source: InteriorCloud, target: InteriorCloud, T_target_source: np.ndarray,
                    distance: float) -> tuple[float, float]:
    """``(share_source, share_target)`` of the module docstring for one transform."""
    T = np.asarray(T_target_source, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("T_target_source must be a finite 4x4 transform")
    if distance <= 0:
        raise ValueError(f"distance must be > 0, got {distance}")
    s = unexplained_share(transform_points(T, source.points), target, distance)
    t = unexplained_share(transform_points(np.linalg.inv(T), target.points), source, distance)
    return s, t
