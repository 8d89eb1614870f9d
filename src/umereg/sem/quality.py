"""Quality measures of an SEM result, and a constructed LiDAR scene to measure them on.

* ``coverage`` — share of raw points within ``2 rho`` of an SEM point (optionally only
  raw points within ``max_range`` of the sensor): nothing observed may be lost.
* ``spacing_cv`` — coefficient of variation of the nearest-neighbour spacing of the SEM
  points (``k=1``; larger ``k`` looks at the k-th neighbour): uniform sampling gives a
  small value (a perfect voxel-centre surface has most spacings equal to rho).
* ``free_space_violations`` — share of SEM points that lie in space a set of rays saw
  through: a ray passes within ``radius`` of the point and ends more than ``margin``
  beyond it. With the rays of *another* scan of the same place (a different viewpoint
  looks into the gap between a car and the wall behind it) this counts invented surfaces.
* ``unsupported_share`` — share of SEM points farther than ``radius`` from every point of
  a reference cloud (e.g. the union of other scans of the same place).
* ``constructed_scan`` — an analytic 64-beam scan (HDL-64-like elevation table) of a
  ground plane, a wall and a box in front of it, with known beam ids and a known gap.
"""

from __future__ import annotations

import numpy as np

from umereg.geometry import KDTree


def coverage(raw: np.ndarray, sem: np.ndarray, rho: float, *, max_range: float | None = None,
             radius_rho: float = 2.0) -> float:
    """Share of raw points (within ``max_range`` of the origin, if given) that have an SEM
    point within ``radius_rho * rho``."""
    raw = np.asarray(raw, dtype=np.float64)[:, :3]
    if max_range is not None:
        raw = raw[np.linalg.norm(raw, axis=1) <= max_range]
    if len(raw) == 0:
        return float("nan")
    if len(sem) == 0:
        return 0.0
    d, _ = KDTree(sem).nearest(raw)
    return float(np.mean(d <= radius_rho * rho))


def spacing_cv(sem: np.ndarray, *, k: int = 1, max_range: float | None = None) -> float:
    """Coefficient of variation (std / mean) of the distance of each SEM point to its k-th
    nearest other SEM point (points within ``max_range`` of the origin, if given)."""
    sem = np.asarray(sem, dtype=np.float64)
    if len(sem) <= k:
        return float("nan")
    d, _ = KDTree(sem).knn(sem, k + 1)
    nn = d[:, k]
    if max_range is not None:
        nn = nn[np.linalg.norm(sem, axis=1) <= max_range]
    return float(np.std(nn) / np.mean(nn))


def free_space_violations(sem: np.ndarray, ray_ends: np.ndarray, origin: np.ndarray | None = None, *,
                          radius: float, margin: float, k: int = 8) -> float:
    """Share of SEM points that some ray (from ``origin`` to each of ``ray_ends``) passes
    within ``radius`` of and ends more than ``margin`` beyond.

    All in one frame. Candidate rays are the ``k`` nearest in direction; a point is only
    tested against rays that reach past it.
    """
    sem = np.asarray(sem, dtype=np.float64)
    ends = np.asarray(ray_ends, dtype=np.float64)[:, :3]
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    if len(sem) == 0:
        return 0.0
    v = ends - o
    rng = np.linalg.norm(v, axis=1)
    ok = rng > 1e-6
    v, rng = v[ok], rng[ok]
    u = v / rng[:, None]
    s = sem - o
    rs = np.linalg.norm(s, axis=1)
    us = s / np.maximum(rs, 1e-12)[:, None]
    _, idx = KDTree(u).knn(us, k)
    along = np.einsum("qkj,qj->qk", u[idx], s)  # distance along each candidate ray
    perp2 = np.maximum(rs[:, None] ** 2 - along**2, 0.0)
    hit = (perp2 <= radius * radius) & (along > 0) & (rng[idx] > along + margin)
    return float(np.mean(hit.any(axis=1)))


def unsupported_share(sem: np.ndarray, reference: np.ndarray, radius: float) -> float:
    """Share of SEM points farther than ``radius`` from every reference point."""
    if len(sem) == 0:
        return 0.0
    d, _ = KDTree(np.asarray(reference, dtype=np.float64)[:, :3]).nearest(sem)
    return float(np.mean(d > radius))


# --------------------------------------------------------------------------- constructed scene

HDL64_ELEVATIONS_DEG = np.concatenate([
    np.linspace(2.0, -8.33, 32),    # upper block, ~1/3 degree apart
    np.linspace(-8.83, -24.33, 32),  # lower block, 1/2 degree apart
])


def _ray_box(o_dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Entry distance of rays from the origin into an axis-aligned box (inf if missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = lo[None, :] / o_dirs
        t2 = hi[None, :] / o_dirs
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, np.inf)


def constructed_scan(*, n_azimuth: int = 2048, sensor_height: float = 1.73, wall_x: float = 25.0,
                     box: tuple[tuple[float, float, float], tuple[float, float, float]] = ((10.0, -2.0, -1.73), (12.0, 2.0, 0.2)),
                     max_range: float = 80.0, noise: float = 0.01, seed: int = 0,
                     elevations_deg: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A 64-beam scan (sensor at the origin, ground at ``z = -sensor_height``) of the ground,
    a wall ``x = wall_x`` and a box in front of it, written beam after beam (highest beam
    first, azimuth increasing from 0) as a KITTI driver would.

    Returns ``(points (N, 3), ring (N,))``; ring 0 = the highest beam.
    """
    rng = np.random.default_rng(seed)
    el = np.radians(HDL64_ELEVATIONS_DEG if elevations_deg is None else np.asarray(elevations_deg))
    az = np.arange(n_azimuth) * (2 * np.pi / n_azimuth)
    E, A = np.meshgrid(el, az, indexing="ij")
    dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(len(el)), n_azimuth)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dirs[:, 2] < 0, -sensor_height / dirs[:, 2], np.inf)
        t_wall = np.where(dirs[:, 0] > 0, wall_x / dirs[:, 0], np.inf)
    lo, hi = np.asarray(box[0], float), np.asarray(box[1], float)
    t_box = _ray_box(dirs, lo, hi)
    t = np.minimum(np.minimum(t_ground, t_wall), t_box)
    keep = np.isfinite(t) & (t < max_range)
    t = t + rng.normal(0.0, noise, size=t.shape)
    pts = dirs * t[:, None]
    return pts[keep], ring[keep]
