"""Registration error metrics (method.md section 4).

All take estimated and ground-truth 4x4 ``T_target_source`` (or stacks of them).
"""

from __future__ import annotations

import numpy as np

from umereg.geometry import transform_points

NORMAL_PRECISION = (1.5, 0.6)  # (degrees, metres): the paper's "normal" RR threshold
STRICT_PRECISION = (1.0, 0.1)
KITTI_5DEG_2M = (5.0, 2.0)


def rre_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Relative rotation error arccos((tr(R_est^T R_gt) - 1) / 2) in degrees.

    Evaluated as 2 arcsin(||R_est - R_gt||_F / (2 sqrt 2)), the same angle for rotations
    but well conditioned near zero (arccos loses half the digits there).
    """
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    chord = np.linalg.norm(R_est - R_gt, axis=(-2, -1)) / (2.0 * np.sqrt(2.0))
    return np.degrees(2.0 * np.arcsin(np.clip(chord, 0.0, 1.0)))


def rte(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Relative translation error ||t_est - t_gt|| in metres."""
    return np.linalg.norm(np.asarray(t_est, dtype=np.float64) - np.asarray(t_gt, dtype=np.float64), axis=-1)


def registration_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(RRE degrees, RTE metres)`` of estimated vs ground-truth transform(s)."""
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    return rre_deg(T_est[..., :3, :3], T_gt[..., :3, :3]), rte(T_est[..., :3, 3], T_gt[..., :3, 3])


def registration_recall(rre: np.ndarray, rte_m: np.ndarray, max_rre_deg: float, max_rte_m: float) -> float:
    """Share of pairs with RRE <= max_rre_deg and RTE <= max_rte_m (NaN errors count as failures)."""
    rre = np.asarray(rre, dtype=np.float64)
    rte_m = np.asarray(rte_m, dtype=np.float64)
    if rre.size == 0:
        return float("nan")
    ok = (rre <= max_rre_deg) & (rte_m <= max_rte_m)
    return float(np.mean(ok))


def cube_vertices(half_side: float = 0.5) -> np.ndarray:
    """The 8 vertices (+-half_side, +-half_side, +-half_side)."""
    s = np.array([-1.0, 1.0]) * half_side
    return np.array([[x, y, z] for x in s for y in s for z in s])


def cre(T_est: np.ndarray, T_gt: np.ndarray, half_side: float = 0.5) -> np.ndarray:
    """Cube reprojection error: mean over the 8 vertices v of a cube of ||(R_est - R_gt) v + (t_est - t_gt)||.

    ``half_side=0.5`` is the unit cube of the paper's CRE plot; the training loss L_reg uses
    vertices at +-30 m (``half_side=30``).
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    V = cube_vertices(half_side)
    dR = T_est[..., :3, :3] - T_gt[..., :3, :3]
    dt = T_est[..., :3, 3] - T_gt[..., :3, 3]
    diff = np.einsum("...ij,vj->...vi", dR, V) + dt[..., None, :]
    return np.linalg.norm(diff, axis=-1).mean(axis=-1)


def rmse_under(T: np.ndarray, source_points: np.ndarray, target_points: np.ndarray) -> float:
    """RMSE of corresponding points ``||T source_i - target_i||`` (3DMatch's RR uses < 0.2 m)."""
    source_points = np.asarray(source_points, dtype=np.float64)
    target_points = np.asarray(target_points, dtype=np.float64)
    if source_points.shape != target_points.shape or source_points.ndim != 2:
        raise ValueError("source_points and target_points must be matching (N, 3) arrays")
    d = transform_points(T, source_points) - target_points
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


RMSE_POINTS = 20_000  # source points an estimate's RMSE is taken on (seeded subsample)


def rmse_against_truth(T_est: np.ndarray, T_gt: np.ndarray, source_points: np.ndarray,
                       max_points: int = RMSE_POINTS) -> float | None:
    """RMSE of the source points under ``T_est`` against under ``T_gt`` (3DMatch's RR counts
    < 0.2 m), on at most ``max_points`` of them (a seeded subsample); None for no points."""
    src = np.asarray(source_points)
    if len(src) > max_points:
        src = src[np.random.default_rng(0).choice(len(src), max_points, replace=False)]
    if len(src) == 0:
        return None
    diff = transform_points(T_est, src) - transform_points(T_gt, src)
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))
