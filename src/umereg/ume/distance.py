"""Grassmann projection-Frobenius distance between UME descriptors (method.md §1.5).

Q = reduced QR of H (M x 4), P = Q Q^T and

    d_pF(X, Y) = ||P_X - P_Y||_F / sqrt(2) = sqrt(4 - ||Q_X^T Q_Y||_F^2)   in [0, 2].

||Q_X^T Q_Y||_F^2 = <vec P_X, vec P_Y>, and P is symmetric, so each descriptor becomes
one vector of its M(M+1)/2 upper-triangle entries (off-diagonals scaled by sqrt 2) and the
whole distance matrix is one GEMM, chunked over source rows to bound memory.
"""

from __future__ import annotations

import numba as nb
import numpy as np


def grassmann_bases(H: np.ndarray) -> np.ndarray:
    """Orthonormal bases Q (K, M, 4) of the column spaces of H (K, M, 4) (reduced QR)."""
    Q, _ = np.linalg.qr(np.asarray(H, dtype=np.float64), mode="reduced")
    return Q


def projection_vectors(Q: np.ndarray, dtype=np.float32) -> np.ndarray:
    """Half-vectorised projections: (K, M(M+1)/2) rows with <v_X, v_Y> = ||Q_X^T Q_Y||_F^2."""
    Q = np.ascontiguousarray(Q, dtype=np.float64)
    return _projection_vectors(Q).astype(dtype, copy=False)


@nb.njit(cache=True, nogil=True)
def _projection_vectors(Q):
    """Upper triangle of P = Q Q^T per row, off-diagonals scaled by sqrt(2)."""
    k, m, r = Q.shape
    out = np.empty((k, m * (m + 1) // 2), np.float64)
    s2 = np.sqrt(2.0)
    for n in range(k):
        j = 0
        for a in range(m):
            for b in range(a, m):
                v = 0.0
                for c in range(r):
                    v += Q[n, a, c] * Q[n, b, c]
                out[n, j] = v if a == b else v * s2
                j += 1
    return out


def dpf(Q_x: np.ndarray, Q_y: np.ndarray) -> np.ndarray:
    """Elementwise d_pF between matching stacks of bases (..., M, 4)."""
    s = np.sum(np.einsum("...ia,...ib->...ab", Q_x, Q_y) ** 2, axis=(-2, -1))
    return np.sqrt(np.clip(4.0 - s, 0.0, 4.0))


def dpf_matrix(v_source: np.ndarray, v_target: np.ndarray) -> np.ndarray:
    """Full (Ks, Kt) d_pF matrix from projection vectors (small inputs, tests, Hungarian)."""
    s = np.ascontiguousarray(v_source) @ np.ascontiguousarray(v_target).T
    return np.sqrt(np.clip(4.0 - s, 0.0, 4.0))


def dpf_nearest(
    v_source: np.ndarray,
    v_target: np.ndarray,
    chunk_size: int = 2048,
    precision: str = "fp32",
    rerank: int = 4,
    columns: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest neighbours both ways in d_pF, without storing the full matrix.

    Returns ``(row_index (Ks,), row_distance (Ks,), col_index (Kt,), col_distance (Kt,))``:
    for each source descriptor its d_pF-nearest target, and for each target its nearest
    source (for mutual-NN matching). Ties resolve to the lowest index.

    ``precision="bf16"`` runs the GEMM in bfloat16 (about 5x the fp32 rate on CPUs with
    AMX; ~50x *slower* than fp32 where the CPU lacks native bf16 and torch emulates it, see
    :mod:`umereg.hardware`, so a warning is given there) to shortlist the ``rerank`` most similar targets of each source row, then re-ranks
    that shortlist with exact fp32 similarities: the answer differs from the fp32 search
    only where the true neighbour falls outside the bf16 shortlist (bf16 keeps 8 bits of
    mantissa: similarities near 4 are resolved to ~0.016). Column neighbours are re-scored
    exactly but not re-ranked. ``columns=False`` skips the column side (``col_index`` /
    ``col_distance`` come back empty): nearest-neighbour-softmax matching reads rows only.
    """
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"unknown precision {precision!r}")
    if precision == "fp32":
        return _nearest_fp32(v_source, v_target, chunk_size, columns)
    return _nearest_bf16(v_source, v_target, chunk_size, rerank, columns)


def _to_distance(similarity: np.ndarray) -> np.ndarray:
    return np.sqrt(np.clip(4.0 - np.asarray(similarity, dtype=np.float64), 0.0, 4.0))


def _nearest_fp32(v_source, v_target, chunk_size, columns=True):
    """Exact search with NumPy's fp32 GEMM (no torch)."""
    vs = np.ascontiguousarray(v_source, dtype=np.float32)
    vt_T = np.ascontiguousarray(np.asarray(v_target, dtype=np.float32).T)
    ks, kt = vs.shape[0], vt_T.shape[1]
    row_arg = np.empty(ks, np.int64)
    row_best = np.empty(ks, np.float32)
    col_best = np.full(kt, -np.inf, np.float32)
    col_arg = np.zeros(kt, np.int64)
    for start in range(0, ks, chunk_size):
        s = vs[start : start + chunk_size] @ vt_T  # similarity ||Q_x^T Q_y||^2
        if columns:
            _best_both_ways(s, start, row_arg, row_best, col_arg, col_best)
        else:
            arg = s.argmax(axis=1)
            row_arg[start : start + len(s)] = arg
            row_best[start : start + len(s)] = s[np.arange(len(s)), arg]
    if not columns:
        return row_arg, _to_distance(row_best), np.zeros(0, np.int64), np.zeros(0)
    return row_arg, _to_distance(row_best), col_arg, _to_distance(col_best)


@nb.njit(cache=True, nogil=True)
def _best_both_ways(s, start, row_arg, row_best, col_arg, col_best):
    """Row maxima of the chunk ``s`` (rows ``start``...) and running column maxima, in one
    row-major pass (NumPy's ``argmax(axis=0)`` walks the chunk column-wise, ~15x slower).
    Ties keep the lowest index both ways."""
    n, m = s.shape
    for i in range(n):
        best = s[i, 0]
        arg = 0
        for j in range(m):
            v = s[i, j]
            if v > best:
                best = v
                arg = j
            if v > col_best[j]:
                col_best[j] = v
                col_arg[j] = start + i
        row_arg[start + i] = arg
        row_best[start + i] = best


def _nearest_bf16(v_source, v_target, chunk_size, rerank, columns=True):
    """bf16 GEMM shortlist (torch: AMX / AVX512-BF16), exact fp32 re-rank."""
    from umereg.errors import require_torch

    torch = require_torch("matching with precision bf16")
    from umereg.hardware import native_bf16

    if not native_bf16():  # the GEMM below runs on the CPU
        import warnings

        warnings.warn("precision bf16 on a CPU without native bf16 (AVX512-BF16 / AMX): torch emulates it, "
                      "~50x slower than fp32; use precision fp32 or auto", RuntimeWarning, stacklevel=3)

    vs32 = torch.from_numpy(np.ascontiguousarray(v_source, dtype=np.float32))
    vt32 = torch.from_numpy(np.ascontiguousarray(v_target, dtype=np.float32))
    vs, vt = vs32.bfloat16(), vt32.bfloat16()
    ks, kt = vs.shape[0], vt.shape[0]
    k_short = max(1, min(int(rerank), kt))
    row_arg = torch.empty((ks, k_short), dtype=torch.int64)
    col_best = torch.full((kt,), -torch.inf, dtype=vs.dtype)
    col_arg = torch.zeros(kt, dtype=torch.int64)
    vt_T = vt.T.contiguous()
    for start in range(0, ks, chunk_size):
        s = vs[start : start + chunk_size] @ vt_T  # similarity ||Q_x^T Q_y||^2
        n = s.shape[0]
        row_arg[start : start + n] = s.topk(k_short, dim=1).indices
        cbest, carg = s.max(dim=0)
        better = cbest > col_best
        col_best = torch.where(better, cbest, col_best)
        col_arg = torch.where(better, carg + start, col_arg)
    # exact similarities of the shortlisted neighbours, best of them; the shortlist is
    # sorted by bf16 similarity, so on exact ties keep the lowest index
    exact = torch.einsum("kd,kjd->kj", vs32, vt32[row_arg])
    order = torch.argsort(row_arg, dim=1)
    exact_o = torch.gather(exact, 1, order)
    j = exact_o.argmax(dim=1, keepdim=True)
    row_best = torch.gather(exact_o, 1, j)[:, 0]
    row_arg = torch.gather(torch.gather(row_arg, 1, order), 1, j)[:, 0]
    if not columns:
        return row_arg.numpy(), _to_distance(row_best.numpy()), np.zeros(0, np.int64), np.zeros(0)
    col_best = (vt32 * vs32[col_arg]).sum(dim=1)
    return row_arg.numpy(), _to_distance(row_best.numpy()), col_arg.numpy(), _to_distance(col_best.numpy())
