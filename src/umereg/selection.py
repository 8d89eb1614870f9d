"""PC-FCHT hypothesis selection: score every hypothesis by feature correlation (method.md §1.8).

    S(T) = (1 / N_s) sum_p sum_{q in k-NN(T p) in target} kappa(||T p - q||) f~(p) . f~(q)
    kappa(d) = 1 / (1 + (d / sigma)^2)

f~ = w(p) (f(p) - mu): features centred by their mean over both clouds and multiplied by
the local feature variation w(p) = mean over its ``variation_k`` nearest neighbours of
||f(p) - f(q)||. Source points: SEM points voxelised at ``source_voxel``; target points
at ``target_voxel``; each cut at random to ``n_points``.

On the CPU exact k-NN queries for n_hypotheses x n_points points dominate (25 M queries,
~60 s here), so scoring runs coarse-to-fine. Coarse: the kernel sum is precomputed once
as a field F on the cells (size ``field_cell``) within one cell of the target points,
and every hypothesis is scored on ``coarse_points`` source points by one hash lookup each
(points farther from the target surface score 0). Fine: the best ``refine_top`` are
rescored exactly as above with all ``n_points``; the selection is the argmax of that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from umereg.config import SelectionConfig
from umereg.geometry import KDTree, hash_slot, hash_table, voxel_downsample
from umereg.metrics import rre_deg, rte


@nb.njit(cache=True, parallel=True)
def _kernel_correlation(dist, idx, f_src, f_tgt, n_per_hyp, sigma, out):
    # dist/idx: (H * n, k) k-NN of the transformed source points; f_src: (n, M); out: (H,)
    n_h = out.shape[0]
    k = dist.shape[1]
    M = f_src.shape[1]
    inv_s2 = 1.0 / (sigma * sigma)
    for h in nb.prange(n_h):
        total = 0.0
        for i in range(n_per_hyp):
            row = h * n_per_hyp + i
            acc = 0.0
            for j in range(k):
                q = idx[row, j]
                dot = 0.0
                for m in range(M):
                    dot += f_src[i, m] * f_tgt[q, m]
                d = dist[row, j]
                acc += dot / (1.0 + d * d * inv_s2)
            total += acc
        out[h] = total / n_per_hyp


@nb.njit(cache=True, parallel=True)
def _field_correlation(R, t, points, f_src, table_keys, table_vals, field, cell, lo, dims, out):
    # score of each hypothesis: mean_p f~(p) . F(cell(R p + t)); cells off the field score 0
    n = points.shape[0]
    M = f_src.shape[1]
    mask = table_keys.shape[0] - 1
    for h in nb.prange(R.shape[0]):
        total = 0.0
        for i in range(n):
            x = R[h, 0, 0] * points[i, 0] + R[h, 0, 1] * points[i, 1] + R[h, 0, 2] * points[i, 2] + t[h, 0]
            y = R[h, 1, 0] * points[i, 0] + R[h, 1, 1] * points[i, 1] + R[h, 1, 2] * points[i, 2] + t[h, 1]
            z = R[h, 2, 0] * points[i, 0] + R[h, 2, 1] * points[i, 1] + R[h, 2, 2] * points[i, 2] + t[h, 2]
            cx = np.int64(np.floor(x / cell)) - lo[0]
            cy = np.int64(np.floor(y / cell)) - lo[1]
            cz = np.int64(np.floor(z / cell)) - lo[2]
            if cx < 0 or cy < 0 or cz < 0 or cx >= dims[0] or cy >= dims[1] or cz >= dims[2]:
                continue
            key = (cx * dims[1] + cy) * dims[2] + cz
            s = hash_slot(key, mask)
            while table_keys[s] != -1 and table_keys[s] != key:
                s = (s + 1) & mask
            if table_keys[s] == key:
                j = table_vals[s]
                dot = 0.0
                for m in range(M):
                    dot += f_src[i, m] * field[j, m]
                total += dot
        out[h] = total / n


@nb.njit(cache=True, parallel=True)
def _kernel_field(dist, idx, features, sigma, out):
    inv_s2 = 1.0 / (sigma * sigma)
    for c in nb.prange(dist.shape[0]):
        for j in range(dist.shape[1]):
            w = 1.0 / (1.0 + dist[c, j] * dist[c, j] * inv_s2)
            q = idx[c, j]
            for m in range(features.shape[1]):
                out[c, m] += w * features[q, m]


@nb.njit(cache=True, parallel=True)
def _mean_feature_distance(idx, features, out):
    for i in nb.prange(idx.shape[0]):
        acc = 0.0
        for j in range(idx.shape[1]):
            q = idx[i, j]
            d2 = 0.0
            for m in range(features.shape[1]):
                d = features[i, m] - features[q, m]
                d2 += d * d
            acc += np.sqrt(d2)
        out[i] = acc / idx.shape[1]


def local_variation_weights(points: np.ndarray, features: np.ndarray, k: int) -> np.ndarray:
    """w(p) = mean over the k nearest neighbours (excluding p) of ||f(p) - f(q)||."""
    tree = KDTree(points)
    _, nn = tree.knn(points, min(k + 1, len(points)))
    nn = nn[:, 1:]
    if nn.shape[1] == 0:
        return np.ones(len(points))
    out = np.zeros(len(points))
    _mean_feature_distance(np.ascontiguousarray(nn), np.ascontiguousarray(features, dtype=np.float64), out)
    return out


@dataclass
class SelectionResult:
    best: int  # index into the hypotheses
    scores: np.ndarray  # (H,) fine score for the refined ones, coarse score elsewhere
    refined: np.ndarray  # indices of the hypotheses that got the fine score, best first
    confidence: float
    coarse: np.ndarray | None = None  # (H,) the coarse (field) score of every hypothesis


@dataclass
class SelectionSource:
    """A cloud prepared as the source side of PC-FCHT (independent of the other cloud)."""

    points: np.ndarray  # (n, 3) voxelised at source_voxel, cut to n_points
    features: np.ndarray  # (n, M) float64, raw
    weights: np.ndarray  # (n,) local feature variation w(p)
    order: np.ndarray  # (n,) fixed random order: the coarse subset is a prefix of the fine set


@dataclass
class SelectionTarget:
    """A cloud prepared as the target side: its kd-tree and the kernel field split as
    F(c) = F1(c) - mu F0(c), so the pair's feature mean mu enters at pair time only."""

    points: np.ndarray
    features: np.ndarray
    weights: np.ndarray
    tree: KDTree
    field_weighted: np.ndarray  # F1 (C, M) = sum kappa w f
    field_mass: np.ndarray  # F0 (C,) = sum kappa w
    field_table: tuple[np.ndarray, np.ndarray]
    field_lo: np.ndarray
    field_dims: np.ndarray


def _cut(points: np.ndarray, voxel: float, n_points: int, rng: np.random.Generator):
    pts, idx = voxel_downsample(points, voxel, seed=int(rng.integers(2**31)))
    if len(idx) > n_points:
        keep = rng.choice(len(idx), n_points, replace=False)
        pts, idx = pts[keep], idx[keep]
    return pts, idx


def _features_at(features, idx: np.ndarray) -> np.ndarray:
    """Rows ``idx`` of the (N, M) ``features``, or ``features(idx)`` when it computes them."""
    return np.asarray(features(idx) if callable(features) else features[idx], dtype=np.float64)


def prepare_selection_source(points: np.ndarray, features, config: SelectionConfig,
                             rng: np.random.Generator) -> SelectionSource:
    """The source side on at most ``n_points`` points. ``features``: (N, M) per point, or a
    function of point indices that computes only the rows asked for."""
    src, si = _cut(points, config.source_voxel, config.n_points, rng)
    fs = _features_at(features, si)
    ws = local_variation_weights(src, fs, config.variation_k)
    return SelectionSource(src, fs, ws, rng.permutation(len(src)))


def prepare_selection_target(points: np.ndarray, features, config: SelectionConfig,
                             rng: np.random.Generator) -> SelectionTarget:
    """Target points, weights, kd-tree and the kernel field F on the cells within one cell
    of a target point (cell = field_cell): F(c) = sum over the k-NN q of the cell centre
    of kappa(||c - q||) f~(q). Elsewhere F is taken as 0: a point that far from the target
    surface contributes little and only noise."""
    tgt, ti = _cut(points, config.target_voxel, config.n_points, rng)
    ft = _features_at(features, ti)
    wt = local_variation_weights(tgt, ft, config.variation_k)
    tree = KDTree(tgt)
    g = config.field_cell
    base = np.floor(tgt / g).astype(np.int64)
    lo = base.min(axis=0) - 2
    dims = base.max(axis=0) - lo + 3
    rel = base - lo
    key0 = (rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2]
    offsets = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    key_offsets = (offsets[:, 0] * dims[1] + offsets[:, 1]) * dims[2] + offsets[:, 2]
    keys = np.unique((key0[:, None] + key_offsets[None]).ravel())
    cells = np.stack([keys // (dims[1] * dims[2]), (keys // dims[2]) % dims[1], keys % dims[2]], axis=1) + lo
    k = min(config.k, len(tgt))
    dist, idx = tree.knn((cells + 0.5) * g, k)
    # F1 from the weighted features, F0 from the weights alone (one extra column)
    wf = np.ascontiguousarray(np.concatenate([ft * wt[:, None], wt[:, None]], axis=1))
    field = np.zeros((len(keys), wf.shape[1]))
    _kernel_field(dist, idx, wf, float(config.sigma), field)
    return SelectionTarget(tgt, ft, wt, tree, field[:, :-1], field[:, -1], hash_table(keys), lo, dims)


class FeatureCorrelationScorer:
    """PC-FCHT scorer of one pair: features centred by their mean over both clouds and
    weighted by the local feature variation, f~ = w (f - mu).

    Build it from raw arrays (prepares both sides), or with :meth:`from_prepared` from a
    :class:`SelectionSource` and a :class:`SelectionTarget` prepared once per cloud.
    """

    def __init__(
        self,
        source_points: np.ndarray,
        source_features: np.ndarray,
        target_points: np.ndarray,
        target_features: np.ndarray,
        config: SelectionConfig,
        rng: np.random.Generator,
    ):
        src = prepare_selection_source(source_points, source_features, config, rng)
        tgt = prepare_selection_target(target_points, target_features, config, rng)
        self._init(src, tgt, config)

    @classmethod
    def from_prepared(cls, source: SelectionSource, target: SelectionTarget,
                      config: SelectionConfig) -> "FeatureCorrelationScorer":
        self = cls.__new__(cls)
        self._init(source, target, config)
        return self

    def _init(self, src: SelectionSource, tgt: SelectionTarget, config: SelectionConfig) -> None:
        self.config = config
        mu = (src.features.sum(axis=0) + tgt.features.sum(axis=0)) / (len(src.features) + len(tgt.features))
        self.source_points = src.points
        self.source_features = (src.features - mu) * src.weights[:, None]
        self.target_features = (tgt.features - mu) * tgt.weights[:, None]
        self.target_tree = tgt.tree
        self.order = src.order
        self.field = (tgt.field_weighted - tgt.field_mass[:, None] * mu[None]).astype(np.float32)
        self.field_table = tgt.field_table
        self.field_lo, self.field_dims = tgt.field_lo, tgt.field_dims

    def score_field(self, R: np.ndarray, t: np.ndarray, n_points: int | None = None) -> np.ndarray:
        """Fast approximate scores (H,) from the precomputed field (one hash lookup per point)."""
        n = len(self.order) if n_points is None else min(n_points, len(self.order))
        sel = self.order[:n]
        # visit the points in voxel order: a hypothesis then moves neighbours into
        # neighbouring cells one after another, which keeps the field lookups in cache
        key = np.floor(self.source_points[sel] / self.config.field_cell).astype(np.int64)
        sel = sel[np.lexsort((key[:, 2], key[:, 1], key[:, 0]))]
        out = np.zeros(len(R))
        _field_correlation(
            np.ascontiguousarray(R, dtype=np.float64), np.ascontiguousarray(t, dtype=np.float64),
            np.ascontiguousarray(self.source_points[sel]),
            np.ascontiguousarray(self.source_features[sel], dtype=np.float32),
            *self.field_table, self.field, float(self.config.field_cell), self.field_lo, self.field_dims, out,
        )
        return out

    def score(self, R: np.ndarray, t: np.ndarray, n_points: int | None = None) -> np.ndarray:
        """Scores (H,) of hypotheses (R (H,3,3), t (H,3)) on the first ``n_points`` source points."""
        n = len(self.order) if n_points is None else min(n_points, len(self.order))
        sel = self.order[:n]
        p = self.source_points[sel]
        f = np.ascontiguousarray(self.source_features[sel])
        k = min(self.config.k, len(self.target_features))
        out = np.zeros(len(R))
        # chunk hypotheses so the k-NN buffers stay near 2M queries
        step = max(1, 2_000_000 // max(n, 1))
        for a in range(0, len(R), step):
            Rc, tc = R[a : a + step], t[a : a + step]
            moved = (np.einsum("hij,nj->hni", Rc, p) + tc[:, None, :]).reshape(-1, 3)
            dist, idx = self.target_tree.knn(moved, k)
            part = np.zeros(len(Rc))
            _kernel_correlation(dist, idx, f, self.target_features, n, float(self.config.sigma), part)
            out[a : a + step] = part
        return out


def agreement(R: np.ndarray, t: np.ndarray, best: int, candidates: np.ndarray, rre_max: float, rte_max: float) -> float:
    """Share of ``candidates`` whose hypothesis is within (rre_max, rte_max) of hypothesis ``best``."""
    if len(candidates) == 0:
        return 0.0
    e_r = rre_deg(R[candidates], R[best][None])
    e_t = rte(t[candidates], t[best][None])
    return float(np.mean((e_r <= rre_max) & (e_t <= rte_max)))


def select(scorer: FeatureCorrelationScorer, R: np.ndarray, t: np.ndarray,
           prior: SelectionResult | None = None) -> SelectionResult:
    """Coarse-to-fine PC-FCHT argmax and its agreement-based confidence.

    ``prior``: the selection, by the same ``scorer``, of hypotheses that are the first
    ``len(prior.coarse)`` of ``R, t`` (a pass retried with more hypotheses): their coarse and
    exact scores are taken from it instead of being computed again. The result is the same
    as without it."""
    cfg = scorer.config
    if len(R) == 0:
        raise ValueError("no hypotheses to select from")
    m = 0 if prior is None or prior.coarse is None else len(prior.coarse)
    if m > len(R):
        raise ValueError(f"the prior selection has {m} hypotheses, more than the {len(R)} given")
    coarse = np.empty(len(R))
    coarse[:m] = prior.coarse if m else 0.0
    coarse[m:] = scorer.score_field(R[m:], t[m:], cfg.coarse_points)
    scores = coarse.copy()
    top = np.argsort(-coarse, kind="stable")[: cfg.refine_top]
    fine = np.empty(len(top))
    known = np.zeros(len(top), bool)
    if m:
        known = np.isin(top, prior.refined)
        fine[known] = prior.scores[top[known]]
    if not known.all():
        fine[~known] = scorer.score(R[top[~known]], t[top[~known]], cfg.fine_points)
    scores[top] = fine
    ranked = top[np.argsort(-fine, kind="stable")]
    best = int(ranked[0])
    confidence = agreement(R, t, best, ranked[:10], cfg.agree_rre_deg, cfg.agree_rte_m)
    return SelectionResult(best=best, scores=scores, refined=ranked, confidence=confidence, coarse=coarse)
