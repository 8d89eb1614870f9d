"""RTUME: exact recovery without noise, graceful degradation with noise."""

import numpy as np

from umereg.coloring.oracle import OracleColoring
from umereg.estimation import rtume
from umereg.geometry import make_T, random_rotation, transform_points
from umereg.metrics import rre_deg, rte
from umereg.ume.descriptors import ume_from_neighbourhoods


def _pair(rng, n=600, noise=0.0):
    p = rng.uniform(-5, 5, size=(n, 3))
    f = OracleColoring(np.eye(4), seed=int(rng.integers(1000)))(p).astype(np.float64)
    R = random_rotation(rng)
    t = rng.normal(size=3) * 10
    q = transform_points(make_T(R, t), p) + rng.normal(scale=noise, size=p.shape)
    idx = np.arange(n)[None]
    cnt = np.array([n])
    G = ume_from_neighbourhoods(p, f, np.zeros((1, 3)), idx, cnt)
    H = ume_from_neighbourhoods(q, f, np.zeros((1, 3)), idx, cnt)
    return G, H, R, t


def test_rtume_exact_without_noise():
    rng = np.random.default_rng(0)
    for _ in range(50):
        G, H, R, t = _pair(rng)
        R_hat, t_hat = rtume(G, H)
        assert rre_deg(R_hat[0], R) < 1e-6
        assert rte(t_hat[0], t) < 1e-8


def test_rtume_invariant_to_positive_scale_and_centres():
    rng = np.random.default_rng(1)
    G, H, R, t = _pair(rng)
    R1, t1 = rtume(G * 3.7, H * 0.02)
    assert rre_deg(R1[0], R) < 1e-6 and rte(t1[0], t) < 1e-8
    # keypoint-centred descriptors: add the centres back
    c_s = np.array([[1.0, -2.0, 0.5]])
    c_t = transform_points(make_T(R, t), c_s)
    n = G.shape[1]
    Gc = G.copy()
    Hc = H.copy()
    Gc[:, :, 1:] -= G[:, :, :1] * c_s[:, None, :]
    Hc[:, :, 1:] -= H[:, :, :1] * c_t[:, None, :]
    R2, t2 = rtume(Gc, Hc, c_s, c_t)
    assert n == 32 and rre_deg(R2[0], R) < 1e-6 and rte(t2[0], t) < 1e-8


def test_rtume_degrades_gracefully_with_noise():
    """Median errors grow smoothly with point noise (the curve is in docs/rtume.md)."""
    rng = np.random.default_rng(2)
    medians = []
    for sigma in (0.0, 0.01, 0.05, 0.2):
        r, tt = [], []
        for _ in range(20):
            G, H, R, t = _pair(rng, noise=sigma)
            R_hat, t_hat = rtume(G, H)
            r.append(rre_deg(R_hat[0], R))
            tt.append(rte(t_hat[0], t))
        medians.append((np.median(r), np.median(tt)))
    rr = [m[0] for m in medians]
    assert rr[0] < 1e-6
    assert rr[1] < 0.5 and rr[2] < 2.0 and rr[3] < 10.0
    assert rr[1] <= rr[2] <= rr[3]
