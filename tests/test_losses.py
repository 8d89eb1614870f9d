"""The UME training losses: finite, differentiable, and small when the coloring is ideal."""

import numpy as np
import torch

from umereg.coloring.oracle import OracleColoring
from umereg.estimation import rtume
from umereg.geometry import invert_T, make_T, rotation_z, transform_points, voxel_downsample
from umereg.training.losses import LossConfig, rtume_torch, ume_losses
from umereg.ume.descriptors import ume_from_neighbourhoods
from scenes import sample_scene


def _pair():
    rng = np.random.default_rng(0)
    T_ws = make_T(rotation_z(60), [3, 1, 0])
    src, _ = voxel_downsample(transform_points(invert_T(T_ws), sample_scene(rng, 50_000, extent=25)), 0.3, snap_to_centre=True)
    tgt, _ = voxel_downsample(sample_scene(rng, 50_000, extent=25), 0.3, snap_to_centre=True)
    oracle = OracleColoring(T_ws, seed=4)
    return src, tgt, T_ws, oracle(src), oracle.with_pose(np.eye(4))(tgt)


def test_rtume_torch_matches_numpy():
    rng = np.random.default_rng(1)
    p = rng.uniform(-4, 4, size=(400, 3))
    f = OracleColoring(np.eye(4), seed=2)(p).astype(np.float64)
    T = make_T(rotation_z(75), [1, 2, 3])
    q = transform_points(T, p)
    idx, cnt, z = np.arange(400)[None], np.array([400]), np.zeros((1, 3))
    G, H = ume_from_neighbourhoods(p, f, z, idx, cnt), ume_from_neighbourhoods(q, f, z, idx, cnt)
    R_np, t_np = rtume(G, H)
    R_t, t_t = rtume_torch(torch.from_numpy(G), torch.from_numpy(H))
    np.testing.assert_allclose(R_t.numpy(), R_np, atol=1e-7)
    np.testing.assert_allclose(t_t.numpy(), t_np, atol=1e-6)


def test_losses_finite_differentiable_and_small_for_oracle():
    src, tgt, T, fs, ft = _pair()
    cfg = LossConfig(n_keypoints=64, min_nn=100)
    f_src = torch.tensor(fs, requires_grad=True)
    f_tgt = torch.tensor(ft, requires_grad=True)
    out = ume_losses(f_src, f_tgt, src, tgt, T, cfg, np.random.default_rng(0))
    for k in ("pw", "ume", "reg", "total"):
        assert torch.isfinite(out[k]), k
    out["total"].backward()
    assert torch.isfinite(f_src.grad).all() and f_src.grad.abs().sum() > 0
    assert out["n_keypoints"] >= 16
    # random features: the registration loss is much worse than with the oracle
    rnd = torch.nn.functional.normalize(torch.randn(len(src), 32, dtype=torch.float32), dim=1)
    rnd_t = torch.nn.functional.normalize(torch.randn(len(tgt), 32, dtype=torch.float32), dim=1)
    bad = ume_losses(rnd, rnd_t, src, tgt, T, cfg, np.random.default_rng(0))
    assert bad["reg"] > 3 * out["reg"]
    assert bad["ume"] > out["ume"]


def test_pointwise_only_mode():
    src, tgt, T, fs, ft = _pair()
    out = ume_losses(torch.tensor(fs), torch.tensor(ft), src, tgt, T, LossConfig(), np.random.default_rng(0), use_ume_losses=False)
    assert float(out["ume"]) == 0.0 and float(out["reg"]) == 0.0 and torch.isfinite(out["pw"])
