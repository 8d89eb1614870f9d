"""Training-free geometric coloring: multi-scale covariance shape features.

For every point and every radius r in ``scales`` the covariance of its r-neighbourhood
(capped at ``max_nn`` neighbours, seeded random subset) gives eigenvalues
l1 >= l2 >= l3 >= 0. From them, 8 rotation-invariant and (on SEM-equalised clouds)
sampling-robust descriptors per scale:

    linearity (l1-l2)/l1, planarity (l2-l3)/l1, scattering l3/l1, omnivariance
    (l1 l2 l3)^(1/3)/l1, anisotropy (l1-l3)/l1, eigenentropy / ln 3, change of curvature
    l3/(l1+l2+l3), and spread sqrt(l1+l2+l3)/r.

With 4 scales this is M = 32 features, all in [0, 1], L2-normalised per point. It is the
fallback when no learned weights are installed: far weaker than the learned coloring on
real scans (see docs/geometric_coloring.md), but deterministic and free.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from umereg.geometry import radius_neighbours, voxel_downsample

N_PER_SCALE = 8


@nb.njit(cache=True, parallel=True)
def _covariances(points, idx, cnt, cov):
    for i in nb.prange(idx.shape[0]):
        n = cnt[i]
        if n < 3:
            continue
        mx = 0.0
        my = 0.0
        mz = 0.0
        for j in range(n):
            p = idx[i, j]
            mx += points[p, 0]
            my += points[p, 1]
            mz += points[p, 2]
        mx /= n
        my /= n
        mz /= n
        sxx = sxy = sxz = syy = syz = szz = 0.0
        for j in range(n):
            p = idx[i, j]
            dx = points[p, 0] - mx
            dy = points[p, 1] - my
            dz = points[p, 2] - mz
            sxx += dx * dx
            sxy += dx * dy
            sxz += dx * dz
            syy += dy * dy
            syz += dy * dz
            szz += dz * dz
        cov[i, 0, 0] = sxx / n
        cov[i, 0, 1] = sxy / n
        cov[i, 0, 2] = sxz / n
        cov[i, 1, 0] = sxy / n
        cov[i, 1, 1] = syy / n
        cov[i, 1, 2] = syz / n
        cov[i, 2, 0] = sxz / n
        cov[i, 2, 1] = syz / n
        cov[i, 2, 2] = szz / n


def shape_features(points: np.ndarray, radius: float, max_nn: int = 64, seed: int = 0,
                   at: np.ndarray | None = None) -> np.ndarray:
    """The 8 eigenvalue features of each point's ``radius``-neighbourhood, (N, 8) float64.

    The neighbourhood is taken from the cloud voxelised at radius / 6 (about 100 support
    points per full disc): the covariance of a ball barely changes, the search gets ~4x
    cheaper at the largest scales. ``at`` (point indices): only those points' rows, the
    same values as those rows of the whole cloud's.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    support, _ = voxel_downsample(points, radius / 6.0)
    support = np.ascontiguousarray(support)
    # rows of ``at`` searched alone draw the capped subsets the whole cloud's search draws
    queries = points if at is None else points[np.asarray(at, dtype=np.int64)]
    ids = 0 if at is None else np.asarray(at, dtype=np.int64)
    idx, cnt = radius_neighbours(support, queries, radius, max_nn, seed, index_offset=ids)
    cov = np.zeros((len(queries), 3, 3))
    _covariances(support, idx, cnt, cov)
    lam = np.linalg.eigvalsh(cov)[:, ::-1].clip(min=0.0)  # l1 >= l2 >= l3
    l1, l2, l3 = lam[:, 0], lam[:, 1], lam[:, 2]
    total = lam.sum(axis=1)
    ok = l1 > 1e-12
    safe1 = np.where(ok, l1, 1.0)
    safet = np.where(ok, total, 1.0)
    e = lam / safet[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        entropy = -np.sum(np.where(e > 0, e * np.log(np.where(e > 0, e, 1.0)), 0.0), axis=1) / np.log(3.0)
    feats = np.stack(
        [
            (l1 - l2) / safe1,
            (l2 - l3) / safe1,
            l3 / safe1,
            np.cbrt(l1 * l2 * l3) / safe1,
            (l1 - l3) / safe1,
            entropy,
            l3 / safet,
            np.sqrt(total) / radius,
        ],
        axis=1,
    )
    feats[~ok] = 0.0
    return np.clip(feats, 0.0, 1.0)


class GeometricColoring:
    """Multi-scale covariance features, L2-normalised (see module docstring)."""

    name = "geometric"

    def __init__(self, scales: tuple[float, ...] = (0.9, 1.5, 2.4, 3.6), max_nn: int = 64, seed: int = 0):
        if not scales:
            raise ValueError("GeometricColoring needs at least one scale")
        self.scales = tuple(float(s) for s in scales)
        self.max_nn = max_nn
        self.seed = seed
        self.dim = N_PER_SCALE * len(self.scales)

    def __call__(self, points: np.ndarray, origin: np.ndarray | None = None, at: np.ndarray | None = None) -> np.ndarray:
        """Features of every point, or of the points indexed by ``at`` only (the same rows)."""
        feats = np.concatenate(
            [shape_features(points, r, self.max_nn, self.seed + i, at) for i, r in enumerate(self.scales)], axis=1
        )
        norm = np.linalg.norm(feats, axis=1, keepdims=True)
        feats = np.where(norm > 0, feats / np.where(norm > 0, norm, 1.0), 1.0 / np.sqrt(self.dim))
        return feats.astype(np.float32)
