"""The three UME training losses (method.md §3), differentiable in torch.

    L = 0.5 L_pw + 0.5 L_UME + 0.25 L_reg

All take per-point features of the SEM points of a source and a target cloud (torch
tensors with grad), the points themselves (numpy, float64) and the ground truth
``T_target_source``. Index sets (positives, keypoints, neighbourhoods) are computed in
numpy without grad by ``make_batch_indices``; the losses are then pure torch ops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from umereg.geometry import KDTree, radius_neighbours, transform_points
from umereg.metrics import cube_vertices


@dataclass
class LossConfig:
    w_pw: float = 0.5
    w_ume: float = 0.5
    w_reg: float = 0.25
    tau_pw: float = 0.1
    tau_ume: float = 0.1
    positive_radius: float = 0.15  # rho / 2
    n_positives: int = 512
    negative_min_distance: float = 5.0
    n_keypoints: int = 256
    overlap_radius: float = 0.6
    radius: float = 5.0
    max_nn: int = 750
    min_nn: int = 300
    sv_tol: float = 1e-5
    cube_half_side: float = 30.0
    min_overlap_ratio: float = 0.75


@dataclass
class PairIndices:
    pos_src: np.ndarray  # (P,) source point index of each positive pair
    pos_tgt: np.ndarray  # (P,) its GT nearest target point
    kp_src: np.ndarray  # (K, 3) source keypoints (source frame)
    kp_tgt: np.ndarray  # (K, 3) the GT-transformed keypoints (target frame)
    nbr_src: np.ndarray  # (K, max_nn) padded -1
    cnt_src: np.ndarray
    nbr_tgt: np.ndarray
    cnt_tgt: np.ndarray
    overlap_ratio: np.ndarray  # (K,) share of source neighbours with a target point within overlap_radius after GT


def make_batch_indices(
    src: np.ndarray, tgt: np.ndarray, T_target_source: np.ndarray, cfg: LossConfig, rng: np.random.Generator
) -> PairIndices:
    """Positives, overlap keypoints and their neighbourhoods for one pair (no grad)."""
    src_in_tgt = transform_points(T_target_source, src)
    d, nn = KDTree(tgt).nearest(src_in_tgt)
    pos = np.where(d <= cfg.positive_radius)[0]
    if len(pos) > cfg.n_positives:
        pos = rng.choice(pos, cfg.n_positives, replace=False)
    overlap = d <= cfg.overlap_radius
    cand = np.where(overlap)[0]
    rng.shuffle(cand)
    cand = cand[: cfg.n_keypoints * 4]
    idx_s, cnt_s = radius_neighbours(src, src[cand], cfg.radius, cfg.max_nn, int(rng.integers(1 << 30)))
    keep = cnt_s >= cfg.min_nn
    cand, idx_s, cnt_s = cand[keep][: cfg.n_keypoints], idx_s[keep][: cfg.n_keypoints], cnt_s[keep][: cfg.n_keypoints]
    kp_s = src[cand]
    kp_t = src_in_tgt[cand]
    idx_t, cnt_t = radius_neighbours(tgt, kp_t, cfg.radius, cfg.max_nn, int(rng.integers(1 << 30)))
    valid = idx_s >= 0
    ratio = np.where(valid, overlap[np.where(valid, idx_s, 0)], False).sum(axis=1) / np.maximum(cnt_s, 1)
    return PairIndices(pos, nn[pos], kp_s, kp_t, idx_s, cnt_s, idx_t, cnt_t, ratio)


def pointwise_infonce(f_src: torch.Tensor, f_tgt: torch.Tensor, src_points: np.ndarray, ix: PairIndices, cfg: LossConfig) -> torch.Tensor:
    """L_pw: InfoNCE over GT positives; negatives are the other positives farther than 5 m."""
    if len(ix.pos_src) < 2:
        return f_src.sum() * 0.0
    a = f_src[torch.from_numpy(ix.pos_src)]
    q = f_tgt[torch.from_numpy(ix.pos_tgt)]
    logits = a @ q.T / cfg.tau_pw  # (P, P)
    x = src_points[ix.pos_src]
    far = torch.from_numpy(np.linalg.norm(x[:, None] - x[None], axis=2) > cfg.negative_min_distance)
    eye = torch.eye(len(x), dtype=torch.bool)
    masked = logits.masked_fill(~(far | eye), float("-inf"))
    return -(torch.diagonal(logits) - torch.logsumexp(masked, dim=1)).mean()


def ume_descriptors_torch(points: np.ndarray, features: torch.Tensor, centres: np.ndarray, idx: np.ndarray, cnt: np.ndarray) -> torch.Tensor:
    """Differentiable keypoint-centred UME descriptors (K, M, 4) (same formula as umereg.ume)."""
    valid = torch.from_numpy(idx >= 0)
    safe = torch.from_numpy(np.where(idx >= 0, idx, 0))
    rel = torch.from_numpy(points)[safe] - torch.from_numpy(centres)[:, None, :]  # (K, n, 3) float64
    f = features[safe] * valid[..., None].to(features.dtype)  # (K, n, M)
    f = f.double()
    zero = f.sum(dim=1)  # (K, M)
    first = torch.einsum("knm,knc->kmc", f, rel)
    H = torch.cat([zero[..., None], first], dim=2)
    return H / torch.from_numpy(np.maximum(cnt, 1)).double()[:, None, None]


def _full_rank(H: torch.Tensor, tol: float) -> torch.Tensor:
    with torch.no_grad():
        s = torch.linalg.svdvals(H)
    return (s > tol).sum(dim=1) == 4


def ume_contrastive(H_s: torch.Tensor, H_t: torch.Tensor, cfg: LossConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """L_UME: row-wise softmax over (1 - d_pF) / tau with the positive on the diagonal.

    Returns the loss and the mask of keypoints kept (full-rank on both sides)."""
    ok = _full_rank(H_s, cfg.sv_tol) & _full_rank(H_t, cfg.sv_tol)
    if ok.sum() < 2:
        return H_s.sum() * 0.0, ok
    Qs, _ = torch.linalg.qr(H_s[ok])
    Qt, _ = torch.linalg.qr(H_t[ok])
    s = torch.einsum("ima,jmb->ijab", Qs, Qt).pow(2).sum(dim=(2, 3))  # ||Qs_i^T Qt_j||^2
    d = torch.sqrt(torch.clamp(4.0 - s, min=1e-12))
    logits = (1.0 - d) / cfg.tau_ume
    target = torch.arange(len(logits))
    return torch.nn.functional.cross_entropy(logits.float(), target), ok


def rtume_torch(G: torch.Tensor, H: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable batched RTUME in keypoint-centred coordinates (see umereg.estimation)."""
    m_g, A = G[:, :, 0], G[:, :, 1:]
    m_h, B = H[:, :, 0], H[:, :, 1:]
    a = torch.einsum("km,kmc->kc", m_g, A) / (m_g * m_g).sum(1, keepdim=True)
    b = torch.einsum("km,kmc->kc", m_g, B) / (m_g * m_h).sum(1, keepdim=True)
    A_t = A - m_g[..., None] * a[:, None, :]
    B_t = B - m_h[..., None] * b[:, None, :]
    C = torch.einsum("kmi,kmj->kij", A_t, B_t)
    # a tiny jitter keeps SVD gradients finite when singular values coincide
    C = C + 1e-9 * torch.eye(3, dtype=C.dtype)
    U, _, Vh = torch.linalg.svd(C)
    d = torch.sign(torch.linalg.det(U @ Vh)).detach()
    D = torch.ones(len(C), 3, dtype=C.dtype)
    D[:, 2] = d
    Omega = (U * D[:, None, :]) @ Vh
    R = Omega.transpose(1, 2)
    t = b - torch.einsum("kij,kj->ki", R, a)
    return R, t


def cube_reprojection(
    H_s: torch.Tensor, H_t: torch.Tensor, ok: torch.Tensor, ix: PairIndices, T_target_source: np.ndarray, cfg: LossConfig
) -> torch.Tensor:
    """L_reg: mean cube-vertex error of the RTUME hypotheses of GT-matched descriptors."""
    if ok.sum() < 1:
        return H_s.sum() * 0.0
    R_hat, t_local = rtume_torch(H_s[ok], H_t[ok])
    okn = ok.numpy()
    cs = torch.from_numpy(ix.kp_src[okn])
    ct = torch.from_numpy(ix.kp_tgt[okn])
    t_hat = ct + t_local - torch.einsum("kij,kj->ki", R_hat, cs)
    R = torch.from_numpy(T_target_source[:3, :3])
    t = torch.from_numpy(T_target_source[:3, 3])
    V = torch.from_numpy(cube_vertices(cfg.cube_half_side))
    err = torch.einsum("kij,vj->kvi", R_hat - R, V) + (t_hat - t)[:, None, :]
    per_hyp = err.norm(dim=2).mean(dim=1)
    ratio = torch.from_numpy(ix.overlap_ratio[okn])
    sel = ratio >= cfg.min_overlap_ratio
    if sel.sum() == 0:  # else the better-overlapping half
        sel = ratio >= ratio.median()
    return per_hyp[sel].mean()


def ume_losses(
    f_src: torch.Tensor,
    f_tgt: torch.Tensor,
    src: np.ndarray,
    tgt: np.ndarray,
    T_target_source: np.ndarray,
    cfg: LossConfig,
    rng: np.random.Generator,
    use_ume_losses: bool = True,
) -> dict[str, torch.Tensor]:
    """All losses of one pair: {"pw", "ume", "reg", "total"}; ``use_ume_losses=False`` = point-wise only (ablation)."""
    ix = make_batch_indices(src, tgt, T_target_source, cfg, rng)
    out = {"pw": pointwise_infonce(f_src, f_tgt, src, ix, cfg)}
    if use_ume_losses and len(ix.kp_src) >= 2:
        H_s = ume_descriptors_torch(src, f_src, ix.kp_src, ix.nbr_src, ix.cnt_src)
        H_t = ume_descriptors_torch(tgt, f_tgt, ix.kp_tgt, ix.nbr_tgt, ix.cnt_tgt)
        out["ume"], ok = ume_contrastive(H_s, H_t, cfg)
        out["reg"] = cube_reprojection(H_s, H_t, ok, ix, T_target_source, cfg).float()
        out["n_keypoints"] = torch.tensor(float(ok.sum()))
    else:
        out["ume"] = out["pw"] * 0.0
        out["reg"] = out["pw"] * 0.0
        out["n_keypoints"] = torch.tensor(0.0)
    out["total"] = cfg.w_pw * out["pw"] + cfg.w_ume * out["ume"].float() + cfg.w_reg * out["reg"]
    return out
