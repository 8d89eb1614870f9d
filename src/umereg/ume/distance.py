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
    Qt = torch.from_numpy(np.ascontiguousarray(Q, dtype=np.float64))
    M = Qt.shape[1]
    iu, ju = np.triu_indices(M)
    P = torch.bmm(Qt, Qt.transpose(1, 2))  # (K, M, M); batched BLAS, far faster than einsum
    w = torch.from_numpy(np.where(iu == ju, 1.0, np.sqrt(2.0)))
    flat = P.reshape(len(Qt), M * M)[:, torch.from_numpy(iu * M + ju)]
    return (flat * w).numpy().astype(dtype)


def dpf(Q_x: np.ndarray, Q_y: np.ndarray) -> np.ndarray:
    """Elementwise d_pF between matching stacks of bases (..., M, 4)."""
    s = np.sum(np.einsum("...ia,...ib->...ab", Q_x, Q_y) ** 2, axis=(-2, -1))
    return np.sqrt(np.clip(4.0 - s, 0.0, 4.0))


def dpf_matrix(v_source: np.ndarray, v_target: np.ndarray) -> np.ndarray:
    """Full (Ks, Kt) d_pF matrix from projection vectors (small inputs, tests, Hungarian)."""
    s = torch.from_numpy(np.ascontiguousarray(v_source)) @ torch.from_numpy(np.ascontiguousarray(v_target)).T
    return torch.sqrt(torch.clamp(4.0 - s, 0.0, 4.0)).numpy()


def dpf_nearest(
    v_source: np.ndarray,
    v_target: np.ndarray,
    chunk_size: int = 2048,
    precision: str = "fp32",
    rerank: int = 4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest neighbours both ways in d_pF, without storing the full matrix.

    Returns ``(row_index (Ks,), row_distance (Ks,), col_index (Kt,), col_distance (Kt,))``:
    for each source descriptor its d_pF-nearest target, and for each target its nearest
    source (for mutual-NN matching). Ties resolve to the lowest index.

    ``precision="bf16"`` runs the GEMM in bfloat16 (about 5x the fp32 rate on CPUs with
    AMX) to shortlist the ``rerank`` most similar targets of each source row, then re-ranks
    that shortlist with exact fp32 similarities: the answer differs from the fp32 search
    only where the true neighbour falls outside the bf16 shortlist (bf16 keeps 8 bits of
    mantissa: similarities near 4 are resolved to ~0.016). Column neighbours are re-scored
    exactly but not re-ranked.
    """
    vs32 = torch.from_numpy(np.ascontiguousarray(v_source, dtype=np.float32))
    vt32 = torch.from_numpy(np.ascontiguousarray(v_target, dtype=np.float32))
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"unknown precision {precision!r}")
    vs, vt = (vs32, vt32) if precision == "fp32" else (vs32.bfloat16(), vt32.bfloat16())
    ks, kt = vs.shape[0], vt.shape[0]
    k_short = max(1, min(int(rerank), kt)) if precision != "fp32" else 1
    row_arg = torch.empty((ks, k_short), dtype=torch.int64)
    row_best = torch.empty(ks, dtype=torch.float32)
    col_best = torch.full((kt,), -torch.inf, dtype=vs.dtype)
    col_arg = torch.zeros(kt, dtype=torch.int64)
    vt_T = vt.T.contiguous()
    for start in range(0, ks, chunk_size):
        s = vs[start : start + chunk_size] @ vt_T  # similarity ||Q_x^T Q_y||^2
        n = s.shape[0]
        if k_short == 1:
            best, arg = s.max(dim=1)
            row_best[start : start + n] = best.float()
            row_arg[start : start + n, 0] = arg
        else:
            row_arg[start : start + n] = s.topk(k_short, dim=1).indices
        cbest, carg = s.max(dim=0)
        better = cbest > col_best
        col_best = torch.where(better, cbest, col_best)
        col_arg = torch.where(better, carg + start, col_arg)
    if precision != "fp32":  # exact similarities of the shortlisted neighbours, best of them
        exact = torch.einsum("kd,kjd->kj", vs32, vt32[row_arg])
        # the shortlist is sorted by bf16 similarity; on exact ties keep the lowest index
        order = torch.argsort(row_arg, dim=1)
        exact_o = torch.gather(exact, 1, order)
        j = exact_o.argmax(dim=1, keepdim=True)
        row_best = torch.gather(exact_o, 1, j)[:, 0]
        row_arg = torch.gather(torch.gather(row_arg, 1, order), 1, j)
        col_best = (vt32 * vs32[col_arg]).sum(dim=1)
    row_arg = row_arg[:, 0]
    to_d = lambda s: torch.sqrt(torch.clamp(4.0 - s.double(), 0.0, 4.0)).numpy()  # noqa: E731
    return row_arg.numpy(), to_d(row_best), col_arg.numpy(), to_d(col_best)
