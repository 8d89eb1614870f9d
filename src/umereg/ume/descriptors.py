"""Local UME descriptors (method.md §1.4).

For keypoint k with neighbourhood N_k (points within R, at most ``max_nn``, a seeded
random subset above that):

    H_k = [ sum_p f(p),  sum_p f(p) (p - c_k)^T ] / |N_k|        (M x 4)

with c_k the keypoint. Centring on the keypoint changes neither the column space nor
RTUME's answer and keeps the numbers small. The normaliser is the neighbour count rather
than the reference's sum of all feature values: d_pF and RTUME are invariant to a positive
per-descriptor scale, so the two are equivalent whenever the reference's sum is positive,
and the count cannot change sign when a learned feature sums to about zero.

Covariance: if a cloud is moved by x' = R x + t and f is invariant, the descriptor of the
same neighbourhood becomes H' = H D with D = [[1, 0], [0, R^T]] in keypoint-centred
coordinates (D = [[1, t^T], [0, R^T]] in absolute coordinates).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from umereg.geometry import radius_neighbours


@nb.njit(cache=True, parallel=True, fastmath=False)
def _ume_sums(points, features, centres, idx, cnt, out):
    M = features.shape[1]
    for k in nb.prange(idx.shape[0]):
        n = cnt[k]
        cx, cy, cz = centres[k, 0], centres[k, 1], centres[k, 2]
        # contiguous accumulators over the feature axis vectorise well
        a0 = np.zeros(M)
        a1 = np.zeros(M)
        a2 = np.zeros(M)
        a3 = np.zeros(M)
        for j in range(n):
            p = idx[k, j]
            dx = points[p, 0] - cx
            dy = points[p, 1] - cy
            dz = points[p, 2] - cz
            f = features[p]
            for m in range(M):
                a0[m] += f[m]
                a1[m] += f[m] * dx
                a2[m] += f[m] * dy
                a3[m] += f[m] * dz
        scale = 1.0 / n if n > 0 else 0.0
        for m in range(M):
            out[k, m, 0] = a0[m] * scale
            out[k, m, 1] = a1[m] * scale
            out[k, m, 2] = a2[m] * scale
            out[k, m, 3] = a3[m] * scale


def ume_from_neighbourhoods(
    points: np.ndarray, features: np.ndarray, centres: np.ndarray, idx: np.ndarray, cnt: np.ndarray
) -> np.ndarray:
    """Descriptors (K, M, 4) float64 from padded neighbour lists (see ``radius_neighbours``)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    features = np.ascontiguousarray(features, dtype=np.float64)
    centres = np.ascontiguousarray(centres, dtype=np.float64)
    out = np.zeros((len(centres), features.shape[1], 4))
    _ume_sums(points, features, centres, idx, cnt, out)
    return out


def full_rank_mask(H: np.ndarray, rank_tol: float = 1e-6) -> np.ndarray:
    """True where H (K, M, 4) has 4 singular values above ``rank_tol`` x the largest."""
    if len(H) == 0:
        return np.zeros(0, dtype=bool)
    s = np.linalg.svd(H, compute_uv=False)
    return (s[:, 0] > 0) & (s[:, 3] > rank_tol * s[:, 0])


def local_ume(
    points: np.ndarray,
    features: np.ndarray,
    keypoints: np.ndarray,
    *,
    radius: float,
    max_nn: int,
    min_nn: int = 30,
    rank_tol: float = 1e-6,
    seed: int = 0,
    index_offset: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Local UME descriptors of ``keypoints`` over ``points`` coloured by ``features``.

    Returns ``(H (K, M, 4) float64, valid (K,) bool)``; invalid keypoints have fewer than
    ``min_nn`` neighbours or a rank-deficient H and must not be matched.
    ``index_offset``: the keypoints continue a list already described from that index
    (the neighbour subsets are drawn as one call over the whole list would draw them).
    """
    if len(points) != len(features):
        raise ValueError(f"points ({len(points)}) and features ({len(features)}) differ in length")
    idx, cnt = radius_neighbours(points, keypoints, radius, max_nn, seed, index_offset)
    H = ume_from_neighbourhoods(points, features, keypoints, idx, cnt)
    valid = (cnt >= min_nn) & full_rank_mask(H, rank_tol)
    return H, valid
