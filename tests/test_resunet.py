"""The coloring networks, voxelisation, per-point inference and weight files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from umereg.errors import InputError
from umereg.nn import (
    NETWORKS,
    SparseTensor,
    build_network,
    count_parameters,
    features_for_points,
    load_weights,
    save_weights,
    voxelize,
)


def _scene(n: int = 4000, seed: int = 0) -> np.ndarray:
    """Points on a ground plane and two box walls (metres)."""
    rng = np.random.default_rng(seed)
    g = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-8, 8, n), rng.normal(0, 0.02, n)])
    w1 = np.column_stack([rng.uniform(-3, 3, n // 3), np.full(n // 3, 2.0), rng.uniform(0, 3, n // 3)])
    w2 = np.column_stack([np.full(n // 3, -4.0), rng.uniform(-5, 1, n // 3), rng.uniform(0, 2, n // 3)])
    return np.concatenate([g, w1, w2])


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small inputs: one thread avoids OpenMP stalls on a loaded, shared CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def coords() -> torch.Tensor:
    c, _ = voxelize(_scene(), 0.3)
    return torch.from_numpy(c.astype(np.int64))


@pytest.fixture(scope="module")
def half_model(coords) -> torch.nn.Module:
    torch.manual_seed(0)
    m = build_network("resunet_small2_half")
    m.train()
    with torch.no_grad():  # give BatchNorm realistic running statistics
        m(coords)
    return m.eval()


def test_parameter_counts():
    big = build_network("resunet_small2")
    n = count_parameters(big)
    assert n == 7_173_632  # ~7.2 M: 3x3x3 kernels + head (8224) + BN affine (3712)
    conv = sum(p.numel() for k, p in big.named_parameters() if k.endswith("conv.weight"))
    # 27 * sum(c_in * c_out) over the 18 kernel-3 convs
    assert conv == 27 * 265_248 == 7_161_696
    assert n == conv + (96 * 64 + 64 * 32 + 32) + 2 * 2 * (32 + 64 + 64 + 128 + 256 + 128 + 128 + 64 + 64)
    half = build_network("resunet_small2_half")
    assert 1.7e6 < count_parameters(half) < 1.9e6
    assert set(NETWORKS) >= {"resunet_small2", "resunet_small2_half"}


def test_architecture_shapes():
    m = build_network("resunet_small2")
    enc = [(lv.conv.in_channels, lv.conv.out_channels, lv.conv.stride) for lv in m.encoder]
    assert enc == [(1, 32, 1), (32, 64, 2), (64, 64, 2), (64, 128, 2), (128, 256, 3)]
    dec = [(lv.conv.in_channels, lv.conv.out_channels, lv.conv.stride) for lv in m.decoder]
    assert dec == [(256, 128, 3), (256, 128, 2), (192, 64, 2), (128, 64, 2)]
    assert (m.head1.in_features, m.head1.out_features, m.head1.bias) == (96, 64, None)
    assert (m.head2.in_features, m.head2.out_features) == (64, 32) and m.head2.bias is not None
    biased = [k for k, _ in m.named_parameters() if k.endswith("bias") and "norm" not in k]
    assert biased == ["head2.bias"]


def test_build_network_errors_and_out_dim():
    with pytest.raises(ValueError, match="unknown network"):
        build_network("nope")
    assert build_network("resunet_small2_half", out_dim=16).head2.out_features == 16


def test_forward_shape_norm_and_strides(coords, half_model):
    with torch.no_grad():
        f = half_model(coords)
    assert f.shape == (len(coords), 32) and f.dtype == torch.float32
    torch.testing.assert_close(f.norm(dim=1), torch.ones(len(coords)))
    st = SparseTensor.from_coords(coords)
    with torch.no_grad():
        half_model(st)
    assert sorted(st.manager._sets) == [1, 2, 4, 8, 24]
    # features are not constant across voxels (the net sees geometry)
    assert float(f.std(0).mean()) > 1e-3


def test_permutation_and_translation_equivariance(coords, half_model):
    perm = torch.randperm(len(coords), generator=torch.Generator().manual_seed(1))
    shift = torch.tensor([24 * 5, -24 * 3, 24])  # multiple of the coarsest stride
    with torch.no_grad():
        f = half_model(coords)
        fp = half_model(coords[perm])
        ft = half_model(coords + shift)
    torch.testing.assert_close(fp, f[perm], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ft, f, rtol=1e-5, atol=1e-5)


def test_batched_equals_single(coords, half_model):
    other, _ = voxelize(_scene(2500, seed=3) + [1.0, 0.5, 0.0], 0.3)
    other = torch.from_numpy(other.astype(np.int64))
    both = torch.cat([coords, other])
    batch = torch.cat([torch.zeros(len(coords)), torch.ones(len(other))]).long()
    with torch.no_grad():
        fb = half_model(both, batch=batch)
        f0 = half_model(coords)
        f1 = half_model(other)
    torch.testing.assert_close(fb[: len(coords)], f0, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fb[len(coords):], f1, rtol=1e-5, atol=1e-5)


def test_training_step_reduces_loss(coords):
    torch.manual_seed(0)
    m = build_network("resunet_small2_half", out_dim=8)
    target = torch.nn.functional.normalize(torch.randn(len(coords), 8), dim=1)
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    losses = []
    for _ in range(4):
        loss = (1 - (m(coords) * target).sum(1)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(p.grad is not None for p in m.parameters())
    assert losses[-1] < losses[0]


def test_full_model_forward_backward_bf16(coords):
    torch.manual_seed(0)
    m = build_network("resunet_small2")
    sub = coords[:1500]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        f = m(sub)
    assert f.shape == (1500, 32) and f.dtype == torch.float32
    (f[:, 0]).sum().backward()
    assert m.encoder[0].conv.weight.grad.dtype == torch.float32
    assert torch.isfinite(m.encoder[0].conv.weight.grad).all()


def test_bf16_close_to_fp32(coords, half_model):
    with torch.no_grad():
        a = half_model(coords)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            b = half_model(coords)
    cos = (a * b).sum(1)
    assert float(cos.mean()) > 0.999 and float(cos.min()) > 0.99


def test_voxelize():
    p = np.array([[0.0, 0.0, 0.0], [0.29, 0.1, 0.2], [-0.01, 0.0, 0.0], [0.31, -0.3, 0.6], [0.1, 0.1, 0.1]])
    c, p2v = voxelize(p, 0.3)
    assert c.dtype == np.int32 and p2v.dtype == np.int64
    np.testing.assert_array_equal(c[p2v], np.floor(p / 0.3).astype(np.int32))
    assert len(c) == 3 and len(np.unique(c, axis=0)) == 3
    c0, p0 = voxelize(np.zeros((0, 3)), 0.3)
    assert c0.shape == (0, 3) and p0.shape == (0,)
    with pytest.raises(InputError):
        voxelize(np.zeros((3, 2)), 0.3)
    with pytest.raises(InputError):
        voxelize(np.array([[np.nan, 0, 0]]), 0.3)
    with pytest.raises(InputError):
        voxelize(p, 0.0)


def test_features_for_points(half_model):
    pts = _scene(1500, seed=5)
    f = features_for_points(half_model, pts, 0.3, bf16=False)
    assert f.shape == (len(pts), 32) and f.dtype == np.float32
    c, p2v = voxelize(pts, 0.3)
    with torch.no_grad():
        fv = half_model(torch.from_numpy(c.astype(np.int64))).numpy()
    np.testing.assert_allclose(f, fv[p2v], rtol=1e-5, atol=1e-6)
    same = p2v == p2v[0]
    assert np.allclose(f[same], f[0])
    fb = features_for_points(half_model, pts, 0.3, bf16=True)
    assert float((fb * f).sum(1).mean()) > 0.999
    assert not half_model.training


def test_weights_roundtrip(tmp_path, half_model, coords):
    path = tmp_path / "w" / "net.pt"
    save_weights(half_model, path, meta={"voxel_size": 0.3, "trained_on": "unit-test"})
    model, meta = load_weights(path)
    assert meta["arch"] == "resunet_small2_half" and meta["voxel_size"] == 0.3
    assert meta["out_dim"] == 32 and not model.training
    with torch.no_grad():
        a = half_model(coords)
        b = model(coords)
    assert float((a * b).sum(1).min()) > 0.999  # fp16 storage
    save_weights(half_model, tmp_path / "full.pt", fp16=False)
    m32, _ = load_weights(tmp_path / "full.pt")
    with torch.no_grad():
        torch.testing.assert_close(m32(coords), a)
    assert (tmp_path / "full.pt").stat().st_size > 1.8 * path.stat().st_size


def test_load_weights_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_weights(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(InputError):
        load_weights(bad)
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a umereg"):
        load_weights(tmp_path / "other.pt")


def test_bf16_default_resolution(monkeypatch):
    from umereg.nn import inference

    big, half = build_network("resunet_small2"), build_network("resunet_small2_half")
    cpu = torch.device("cpu")
    monkeypatch.delenv("UMEREG_NN_BF16", raising=False)
    assert inference._resolve_bf16(None, cpu, big) == inference.bf16_supported("cpu")
    assert inference._resolve_bf16(None, cpu, half) is False  # no speed gain measured
    assert inference._resolve_bf16(True, cpu, half) is True
    monkeypatch.setenv("UMEREG_NN_BF16", "0")
    assert inference._resolve_bf16(None, cpu, big) is False
    monkeypatch.setenv("UMEREG_NN_BF16", "1")
    assert inference._resolve_bf16(None, cpu, half) is True
    assert inference._resolve_bf16(False, cpu, big) is False
