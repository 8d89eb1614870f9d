"""Matched Manifold Detection: descriptor matches -> candidate correspondences (method.md §1.6).

* ``nn_softmax`` (reference): every source keypoint takes its d_pF-nearest target; then
  ``n`` of those matches are drawn without replacement with probability proportional to
  exp((1 - d) / temperature) (Gumbel top-k, seeded).
* ``mutual_nn``: pairs that are each other's nearest neighbour, best first.
* ``hungarian`` (paper): the optimal one-to-one assignment on the d_pF matrix, best first.
"""

from __future__ import annotations

import numpy as np

from umereg.ume.distance import dpf_matrix, dpf_nearest


def sample_softmax(distance: np.ndarray, n: int, temperature: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``min(n, len)`` draws without replacement, p ~ exp((1 - d) / temperature)."""
    logits = (1.0 - np.asarray(distance, dtype=np.float64)) / temperature
    keys = logits + rng.gumbel(size=len(logits))
    n = min(n, len(logits))
    top = np.argpartition(-keys, n - 1)[:n] if n < len(keys) else np.arange(len(keys))
    return top[np.argsort(-keys[top], kind="stable")]


def match(
    v_source: np.ndarray,
    v_target: np.ndarray,
    *,
    method: str = "nn_softmax",
    n: int = 2500,
    temperature: float = 0.05,
    chunk_size: int = 2048,
    precision: str = "fp32",
    bf16_min_pairs: int = 25_000_000,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matches between descriptor sets given as projection vectors.

    ``precision``: ``fp32``, ``bf16`` or ``auto`` (bf16 when there are at least
    ``bf16_min_pairs`` source x target pairs). Returns ``(source_index, target_index, d_pF)``
    of at most ``n`` matches.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    if len(v_source) == 0 or len(v_target) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0)
    if method == "hungarian":
        from scipy.optimize import linear_sum_assignment  # scipy.optimize costs ~1 s to import

        D = dpf_matrix(v_source, v_target).astype(np.float64)
        rows, cols = linear_sum_assignment(D)
        d = D[rows, cols]
        order = np.argsort(d, kind="stable")[:n]
        return rows[order], cols[order], d[order]
    if precision == "auto":  # bf16 needs torch and a CPU that runs it natively; else the exact fp32 search
        from umereg.errors import torch_available
        from umereg.hardware import native_bf16

        large = len(v_source) * len(v_target) >= bf16_min_pairs
        precision = "bf16" if large and native_bf16() and torch_available() else "fp32"
    row_arg, row_d, col_arg, _ = dpf_nearest(v_source, v_target, chunk_size, precision,
                                             columns=method == "mutual_nn")
    if method == "nn_softmax":
        pick = sample_softmax(row_d, n, temperature, rng)
        return pick.astype(np.int64), row_arg[pick], row_d[pick]
    if method == "mutual_nn":
        src = np.arange(len(v_source))
        mutual = col_arg[row_arg] == src
        src = src[mutual]
        order = np.argsort(row_d[src], kind="stable")[:n]
        src = src[order]
        return src, row_arg[src], row_d[src]
    raise ValueError(f"unknown matching method {method!r}")
