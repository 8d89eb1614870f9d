"""RTUME: one closed-form rigid-transform hypothesis per matched descriptor pair (method.md §1.7).

With source descriptor G and target descriptor H (M x 4 each), m_g = G[:, 0],
m_h = H[:, 0], A = G[:, 1:], B = H[:, 1:]:

    a = m_g^T A / m_g^T m_g ;  b = m_g^T B / m_g^T m_h
    A~ = A - m_g a ;  B~ = B - m_h b
    U S V^T = svd(A~^T B~) ;  Omega = U diag(1, 1, sign det(U V^T)) V^T   (estimates R^T)
    R = Omega^T ;  t = b^T - R a^T

Exact without noise and invariant to a positive scale of either descriptor. Descriptors
are keypoint-centred, so the translation in absolute coordinates is
t = c_t + t_local - R c_s.
"""

from __future__ import annotations

import numpy as np


def rtume(
    G: np.ndarray,
    H: np.ndarray,
    source_centres: np.ndarray | None = None,
    target_centres: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Batched RTUME: ``(R (K, 3, 3), t (K, 3))`` mapping source into target coordinates."""
    G = np.asarray(G, dtype=np.float64)
    H = np.asarray(H, dtype=np.float64)
    if G.shape != H.shape or G.ndim != 3 or G.shape[2] != 4:
        raise ValueError(f"G and H must both be (K, M, 4), got {G.shape} and {H.shape}")
    m_g, A = G[:, :, 0], G[:, :, 1:]
    m_h, B = H[:, :, 0], H[:, :, 1:]
    gg = np.einsum("km,km->k", m_g, m_g)
    gh = np.einsum("km,km->k", m_g, m_h)
    gg = np.where(np.abs(gg) > 1e-300, gg, 1e-300)
    gh = np.where(np.abs(gh) > 1e-300, gh, 1e-300)
    a = np.einsum("km,kmc->kc", m_g, A) / gg[:, None]
    b = np.einsum("km,kmc->kc", m_g, B) / gh[:, None]
    A_t = A - m_g[:, :, None] * a[:, None, :]
    B_t = B - m_h[:, :, None] * b[:, None, :]
    C = np.einsum("kmi,kmj->kij", A_t, B_t)
    U, _, Vt = np.linalg.svd(C)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U[:, :, 2] *= d[:, None]
    Omega = U @ Vt
    R = np.swapaxes(Omega, 1, 2)
    t = b - np.einsum("kij,kj->ki", R, a)
    if source_centres is not None or target_centres is not None:
        cs = np.zeros_like(t) if source_centres is None else np.asarray(source_centres, dtype=np.float64)
        ct = np.zeros_like(t) if target_centres is None else np.asarray(target_centres, dtype=np.float64)
        t = ct + t - np.einsum("kij,kj->ki", R, cs)
    return R, t
