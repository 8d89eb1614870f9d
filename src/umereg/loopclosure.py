"""Loop-closure candidates and their evaluation (pure numpy; scipy for the k-d tree).

Poses are ``T_world_sensor`` stacks (F, 4, 4) of one sequence, frames indexed 0..F-1.
A *pair* ``(i, j)`` always has ``i < j`` (j is the later frame). The transform of a pair
is ``T_i_j = inv(T_world_i) @ T_world_j``: it maps points of frame j into frame i, i.e.
it is the registration of source j into target i.

- :func:`propose_candidates`: pairs whose (odometry) positions are within ``radius_m``
  and at least ``min_gap_frames`` apart in time;
- :func:`all_pairs_within`: every pair in a frame-gap band (when there is no odometry);
- :func:`true_loops`: :func:`propose_candidates` on the ground truth, the real revisits;
- :func:`evaluate_loops`: precision / recall of accepted closures against the ground truth.

Only numpy is imported at module level (scipy and ``umereg.metrics`` on first use).
"""

from __future__ import annotations

import numpy as np

from umereg.errors import InputError

__all__ = ["propose_candidates", "all_pairs_within", "true_loops", "evaluate_loops"]


def _poses(T, name="T_world_sensor") -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"{name} must be an (F, 4, 4) stack of poses, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name} contains NaN or infinite values")
    return T


def _int(v, name, lo) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise InputError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def _radius(r) -> float:
    try:
        r = float(r)
    except (TypeError, ValueError):
        raise InputError(f"radius_m must be a number, got {r!r}") from None
    if not np.isfinite(r) or r < 0:
        raise InputError(f"radius_m must be finite and >= 0, got {r}")
    return r


def propose_candidates(T_world_sensor, radius_m: float, min_gap_frames: int, max_per_frame: int | None = None,
                       stride: int = 1) -> list[tuple[int, int]]:
    """Loop-closure candidates: pairs ``(i, j)``, ``i < j``, ``j - i >= min_gap_frames``,
    whose sensor positions (translation of the poses, 3-D) are at most ``radius_m`` apart.

    ``stride`` only considers later frames ``j`` with ``j % stride == 0`` (all earlier frames
    stay eligible); ``max_per_frame`` keeps, for each later frame ``j``, the nearest
    ``max_per_frame`` earlier frames (ties: the earlier frame first). Returns the pairs
    sorted by ``(i, j)`` as Python ints.
    """
    from scipy.spatial import cKDTree

    T = _poses(T_world_sensor)
    radius_m = _radius(radius_m)
    min_gap = _int(min_gap_frames, "min_gap_frames", 1)
    stride = _int(stride, "stride", 1)
    if max_per_frame is not None:
        max_per_frame = _int(max_per_frame, "max_per_frame", 1)
    p = T[:, :3, 3]
    if len(p) < 2:
        return []
    pairs = cKDTree(p).query_pairs(radius_m, output_type="ndarray").reshape(-1, 2).astype(np.int64)
    pairs = np.sort(pairs, axis=1)  # query_pairs gives i < j already; be explicit
    keep = (pairs[:, 1] - pairs[:, 0] >= min_gap) & (pairs[:, 1] % stride == 0)
    pairs = pairs[keep]
    if max_per_frame is not None and len(pairs):
        d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
        order = np.lexsort((pairs[:, 0], d, pairs[:, 1]))  # by j, then distance, then i
        pairs, jj = pairs[order], pairs[order, 1]
        first = np.searchsorted(jj, jj, side="left")  # start of each j's block
        pairs = pairs[np.arange(len(jj)) - first < max_per_frame]
    if len(pairs):
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return [(int(i), int(j)) for i, j in pairs]


def all_pairs_within(n_frames: int, min_gap_frames: int, max_gap_frames: int | None = None) -> list[tuple[int, int]]:
    """Every pair ``(i, j)``, ``0 <= i < j < n_frames``, with
    ``min_gap_frames <= j - i <= max_gap_frames`` (None: no upper bound), sorted by ``(i, j)``.

    The candidate set when no odometry is available; it has
    ``sum_{d=min_gap}^{min(max_gap, n-1)} (n - d)`` pairs.
    """
    n = _int(n_frames, "n_frames", 0)
    lo = _int(min_gap_frames, "min_gap_frames", 1)
    hi = n - 1 if max_gap_frames is None else min(_int(max_gap_frames, "max_gap_frames", 1), n - 1)
    return [(i, j) for i in range(n) for j in range(i + lo, min(i + hi, n - 1) + 1)]


def true_loops(T_world_sensor_gt, radius_m: float, min_gap_frames: int) -> list[tuple[int, int]]:
    """The real revisits: :func:`propose_candidates` on the ground-truth poses."""
    return propose_candidates(T_world_sensor_gt, radius_m, min_gap_frames)


def _ratio(a: int, b: int) -> float:
    return float(a) / b if b > 0 else float("nan")


def evaluate_loops(accepted, candidates, T_world_sensor_gt, radius_m: float, min_gap_frames: int,
                   rot_thresh_deg: float = 5.0, trans_thresh_m: float = 2.0) -> dict:
    """Precision and recall of accepted loop closures.

    ``accepted``: ``(i, j, T_i_j_est)`` triples, ``T_i_j_est`` (4 x 4) mapping frame j into
    frame i (source j, target i); a triple given with ``i > j`` is read as the pair
    ``(j, i)`` with the inverted transform. ``candidates``: the ``(i, j)`` pairs that were
    proposed (and tried). An accepted closure is *correct* (a true positive) when its
    transform is within ``rot_thresh_deg`` / ``trans_thresh_m`` of the ground truth
    ``T_i_j = inv(T_gt_i) @ T_gt_j``, and a *false positive* otherwise: what corrupts a map
    is a wrong edge, not a right edge between scans a little further apart than
    ``radius_m`` (those are counted as ``tp_beyond_radius``). True loops are
    :func:`true_loops` with ``radius_m`` / ``min_gap_frames``.

    Returns a dict of counts (``n_accepted``, ``n_candidates``, ``n_true_loops``,
    ``n_true_in_candidates``, ``tp``, ``fp``, ``tp_beyond_radius``,
    ``accepted_not_candidate``), ratios (``precision = tp / n_accepted``,
    ``recall`` = correct closures of true loops among the candidates / true loops among
    the candidates - what verification could reach -, ``recall_all`` = the same over
    every true loop; NaN when the denominator is 0), the thresholds, and ``per_pair``: one
    dict per accepted closure (``i``, ``j``, ``true_loop``, ``candidate``, ``rre_deg``,
    ``rte_m``, ``correct``), sorted by ``(i, j)``.
    Duplicate accepted pairs are an error.
    """
    from umereg.metrics import registration_errors

    T_gt = _poses(T_world_sensor_gt, "T_world_sensor_gt")
    n = len(T_gt)
    truth = set(true_loops(T_gt, radius_m, min_gap_frames))

    cand = set()
    for c in candidates:
        i, j = (int(c[0]), int(c[1]))
        if i == j or not (0 <= i < n and 0 <= j < n):
            raise InputError(f"candidate {c!r} is not a pair of distinct frames in 0..{n - 1}")
        cand.add((min(i, j), max(i, j)))

    rows = []
    seen = set()
    for a in accepted:
        if len(a) != 3:
            raise InputError(f"accepted closures must be (i, j, T_i_j) triples, got {a!r}")
        i, j, T_est = int(a[0]), int(a[1]), np.asarray(a[2], dtype=np.float64)
        if T_est.shape != (4, 4) or not np.all(np.isfinite(T_est)):
            raise InputError(f"accepted closure ({i}, {j}): transform must be a finite 4x4 matrix")
        if i == j or not (0 <= i < n and 0 <= j < n):
            raise InputError(f"accepted closure ({i}, {j}) is not a pair of distinct frames in 0..{n - 1}")
        if i > j:
            i, j, T_est = j, i, np.linalg.inv(T_est)
        if (i, j) in seen:
            raise InputError(f"accepted closure ({i}, {j}) is given twice")
        seen.add((i, j))
        rows.append((i, j, T_est))
    rows.sort(key=lambda r: (r[0], r[1]))

    per_pair = []
    tp = fp_wrong = beyond = tp_in_cand = not_cand = 0
    for i, j, T_est in rows:
        T_gt_ij = np.linalg.inv(T_gt[i]) @ T_gt[j]
        rre, rte = registration_errors(T_est, T_gt_ij)
        rre, rte = float(rre), float(rte)
        loop = (i, j) in truth
        in_cand = (i, j) in cand
        correct = bool(rre <= rot_thresh_deg and rte <= trans_thresh_m)
        if correct:
            tp += 1
            tp_in_cand += loop and in_cand
            beyond += not loop
        else:
            fp_wrong += 1
        not_cand += not in_cand
        per_pair.append({"i": i, "j": j, "true_loop": loop, "candidate": in_cand, "rre_deg": rre, "rte_m": rte,
                         "correct": correct})

    n_true_in_cand = len(truth & cand)
    return {
        "n_accepted": len(rows),
        "n_candidates": len(cand),
        "n_true_loops": len(truth),
        "n_true_in_candidates": n_true_in_cand,
        "tp": tp,
        "fp": fp_wrong,
        "tp_beyond_radius": beyond,
        "accepted_not_candidate": not_cand,
        "precision": _ratio(tp, len(rows)),
        "recall": _ratio(tp_in_cand, n_true_in_cand),
        "recall_all": _ratio(tp - beyond, len(truth)),
        "radius_m": float(radius_m),
        "min_gap_frames": int(min_gap_frames),
        "rot_thresh_deg": float(rot_thresh_deg),
        "trans_thresh_m": float(trans_thresh_m),
        "per_pair": per_pair,
    }
