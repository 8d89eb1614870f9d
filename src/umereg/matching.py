"""Matched Manifold Detection: descriptor matches -> candidate correspondences (method.md §1.6).

* ``nn_softmax`` (reference): every source keypoint takes its d_pF-nearest target; then
  ``n`` of those matches are drawn without replacement with probability proportional to
  exp((1 - d) / temperature) (Gumbel top-k, seeded).
* ``mutual_nn``: pairs that are each other's nearest neighbour, best first.
* ``hungarian`` (paper): the optimal one-to-one assignment on the d_pF matrix, best first.

:func:`match` is :func:`search_matches` (the d_pF search, the costly part) followed by
:func:`draw_matches`; a pass retried with more hypotheses draws again from the same search.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umereg.ume.distance import dpf_matrix, dpf_nearest


def sample_softmax(distance: np.ndarray, n: int, temperature: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``min(n, len)`` draws without replacement, p ~ exp((1 - d) / temperature)."""
    logits = (1.0 - np.asarray(distance, dtype=np.float64)) / temperature
    keys = logits + rng.gumbel(size=len(logits))
    n = min(n, len(logits))
    top = np.argpartition(-keys, n - 1)[:n] if n < len(keys) else np.arange(len(keys))
    return top[np.argsort(-keys[top], kind="stable")]


@dataclass(frozen=True)
class MatchSearch:
    """The d_pF search between one source and one target descriptor set: what every draw of
    matches from the pair needs, whatever its ``n``. Made by :func:`search_matches`; a later
    pass with more hypotheses draws from it again instead of repeating the search."""

    method: str
    row_arg: np.ndarray  # (S,) d_pF-nearest target of each source descriptor (nn_softmax, mutual_nn)
    row_d: np.ndarray  # (S,) its distance
    col_arg: np.ndarray | None  # (T,) nearest source of each target (mutual_nn only)
    # hungarian (and any method on empty input): the matches themselves, rows, cols, d, best first
    assignment: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def search_matches(
    v_source: np.ndarray,
    v_target: np.ndarray,
    *,
    method: str = "nn_softmax",
    chunk_size: int = 2048,
    precision: str = "fp32",
    bf16_min_pairs: int = 25_000_000,
) -> MatchSearch:
    """The d_pF search of :func:`match` (its costly part), for :func:`draw_matches`."""
    if method not in ("nn_softmax", "mutual_nn", "hungarian"):
        raise ValueError(f"unknown matching method {method!r}")
    empty = np.zeros(0, dtype=np.int64)
    if len(v_source) == 0 or len(v_target) == 0:
        return MatchSearch(method, empty, np.zeros(0), None, (empty, empty, np.zeros(0)))
    if method == "hungarian":
        from scipy.optimize import linear_sum_assignment  # scipy.optimize costs ~1 s to import

        D = dpf_matrix(v_source, v_target).astype(np.float64)
        rows, cols = linear_sum_assignment(D)
        d = D[rows, cols]
        order = np.argsort(d, kind="stable")
        return MatchSearch(method, empty, np.zeros(0), None, (rows[order], cols[order], d[order]))
    if precision == "auto":  # bf16 needs torch and a CPU that runs it natively; else the exact fp32 search
        from umereg.errors import torch_available
        from umereg.hardware import native_bf16

        large = len(v_source) * len(v_target) >= bf16_min_pairs
        precision = "bf16" if large and native_bf16() and torch_available() else "fp32"
    row_arg, row_d, col_arg, _ = dpf_nearest(v_source, v_target, chunk_size, precision,
                                             columns=method == "mutual_nn")
    return MatchSearch(method, row_arg, row_d, col_arg if method == "mutual_nn" else None)


def draw_matches(search: MatchSearch, *, n: int = 2500, temperature: float = 0.05,
                 rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At most ``n`` matches ``(source_index, target_index, d_pF)`` from a finished search.

    The draws of one search with the same seed are nested: the first ``n`` matches of a draw
    with a larger ``n`` are the draw with ``n`` (Gumbel top-k, and "best first" for the
    other methods)."""
    rng = np.random.default_rng(0) if rng is None else rng
    if search.assignment is not None:
        rows, cols, d = search.assignment
        return rows[:n], cols[:n], d[:n]
    if search.method == "nn_softmax":
        pick = sample_softmax(search.row_d, n, temperature, rng)
        return pick.astype(np.int64), search.row_arg[pick], search.row_d[pick]
    src = np.arange(len(search.row_arg))  # mutual_nn
    src = src[search.col_arg[search.row_arg] == src]
    src = src[np.argsort(search.row_d[src], kind="stable")[:n]]
    return src, search.row_arg[src], search.row_d[src]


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
    of at most ``n`` matches. The same as :func:`draw_matches` of :func:`search_matches`.
    """
    found = search_matches(v_source, v_target, method=method, chunk_size=chunk_size, precision=precision,
                           bf16_min_pairs=bf16_min_pairs)
    return draw_matches(found, n=n, temperature=temperature, rng=rng)
