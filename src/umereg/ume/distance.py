"""Grassmann projection-Frobenius distance between UME descriptors (method.md §1.5).

Q = reduced QR of H (M x 4), P = Q Q^T and

    d_pF(X, Y) = ||P_X - P_Y||_F / sqrt(2) = sqrt(4 - ||Q_X^T Q_Y||_F^2)   in [0, 2].

||Q_X^T Q_Y||_F^2 = <vec P_X, vec P_Y>, and P is symmetric, so each descriptor becomes
one vector of its M(M+1)/2 upper-triangle entries (off-diagonals scaled by sqrt 2) and the
whole distance matrix is one GEMM, chunked over source rows to bound memory.
"""

from __future__ import annotations

import numpy as np
import torch


def grassmann_bases(H: np.ndarray) -> np.ndarray:
    """Orthonormal bases Q (K, M, 4) of the column spaces of H (K, M, 4) (reduced QR)."""
    Q, _ = np.linalg.qr(np.asarray(H, dtype=np.float64), mode="reduced")
    return Q


def projection_vectors(Q: np.ndarray, dtype=np.float32) -> np.ndarray:
    """Half-vectorised projections: (K, M(M+1)/2) rows with <v_X, v_Y> = ||Q_X^T Q_Y||_F^2."""
    Q = np.asarray(Q, dtype=np.float64)
    M = Q.shape[1]
    iu, ju = np.triu_indices(M)
    P = np.einsum("kia,kja->kij", Q, Q)
    w = np.where(iu == ju, 1.0, np.sqrt(2.0))
    return (P[:, iu, ju] * w).astype(dtype)


def dpf(Q_x: np.ndarray, Q_y: np.ndarray) -> np.ndarray:
    """Elementwise d_pF between matching stacks of bases (..., M, 4)."""
    s = np.sum(np.einsum("...ia,...ib->...ab", Q_x, Q_y) ** 2, axis=(-2, -1))
    return np.sqrt(np.clip(4.0 - s, 0.0, 4.0))


def dpf_matrix(v_source: np.ndarray, v_target: np.ndarray) -> np.ndarray:
    """Full (Ks, Kt) d_pF matrix from projection vectors (small inputs, tests, Hungarian)."""
    s = torch.from_numpy(np.ascontiguousarray(v_source)) @ torch.from_numpy(np.ascontiguousarray(v_target)).T
    return torch.sqrt(torch.clamp(4.0 - s, 0.0, 4.0)).numpy()


def dpf_nearest(
    v_source: np.ndarray, v_target: np.ndarray, chunk_size: int = 2048, precision: str = "fp32"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest neighbours both ways in d_pF, without storing the full matrix.

    Returns ``(row_index (Ks,), row_distance (Ks,), col_index (Kt,), col_distance (Kt,))``:
    for each source descriptor its d_pF-nearest target, and for each target its nearest
    source (for mutual-NN matching). Ties resolve to the lowest index.

    ``precision="bf16"`` runs the GEMM in bfloat16 (several times faster on CPUs with
    native bf16) to find the neighbours, then recomputes their distances in fp32.
    """
    vs32 = torch.from_numpy(np.ascontiguousarray(v_source, dtype=np.float32))
    vt32 = torch.from_numpy(np.ascontiguousarray(v_target, dtype=np.float32))
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"unknown precision {precision!r}")
    vs, vt = (vs32, vt32) if precision == "fp32" else (vs32.bfloat16(), vt32.bfloat16())
    ks, kt = vs.shape[0], vt.shape[0]
    row_best = torch.empty(ks, dtype=vs.dtype)
    row_arg = torch.empty(ks, dtype=torch.int64)
    col_best = torch.full((kt,), -torch.inf, dtype=vs.dtype)
    col_arg = torch.zeros(kt, dtype=torch.int64)
    vt_T = vt.T.contiguous()
    for start in range(0, ks, chunk_size):
        s = vs[start : start + chunk_size] @ vt_T  # similarity ||Q_x^T Q_y||^2
        best, arg = s.max(dim=1)
        row_best[start : start + len(best)] = best
        row_arg[start : start + len(best)] = arg
        cbest, carg = s.max(dim=0)
        better = cbest > col_best
        col_best = torch.where(better, cbest, col_best)
        col_arg = torch.where(better, carg + start, col_arg)
    if precision != "fp32":  # exact similarities of the chosen neighbours
        row_best = (vs32 * vt32[row_arg]).sum(dim=1)
        col_best = (vt32 * vs32[col_arg]).sum(dim=1)
    to_d = lambda s: torch.sqrt(torch.clamp(4.0 - s.double(), 0.0, 4.0)).numpy()  # noqa: E731
    return row_arg.numpy(), to_d(row_best), col_arg.numpy(), to_d(col_best)
