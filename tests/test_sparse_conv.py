"""Sparse conv backend vs dense torch conv3d / conv_transpose3d (values and gradients)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from umereg.nn import (
    CoordinateManager,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    kernel_offsets,
    sparse_conv,
)

ALGOS = ["scatter", "gather", "scatter_autograd"]
DT = torch.float64


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small ops: one thread avoids OpenMP stalls on a loaded, shared CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _w_conv(wd: torch.Tensor) -> torch.Tensor:
    """Dense conv3d weight (Cout, Cin, k, k, k) -> sparse (K, Cin, Cout)."""
    co, ci = wd.shape[:2]
    return wd.permute(2, 3, 4, 1, 0).reshape(-1, ci, co).contiguous()


def _w_convT(wd: torch.Tensor) -> torch.Tensor:
    """Dense conv_transpose3d weight (Cin, Cout, k, k, k) -> sparse (K, Cin, Cout)."""
    ci, co = wd.shape[:2]
    return wd.permute(2, 3, 4, 0, 1).reshape(-1, ci, co).contiguous()


def _random_sites(d: int, n: int, gen: torch.Generator) -> torch.Tensor:
    """n distinct dense indices in [0, d)^3, (n, 3) int64."""
    flat = torch.randperm(d**3, generator=gen)[:n]
    return torch.stack([flat // (d * d), (flat // d) % d, flat % d], 1)


def _scatter_dense(idx: torch.Tensor, feats: torch.Tensor, d: int) -> torch.Tensor:
    """(1, C, d, d, d) dense volume, zero except at idx (differentiable in feats)."""
    vol = feats.new_zeros(d, d, d, feats.shape[1])
    vol = vol.index_put((idx[:, 0], idx[:, 1], idx[:, 2]), feats)
    return vol.permute(3, 0, 1, 2).unsqueeze(0)


def _dense_at(vol: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return vol[0][:, idx[:, 0], idx[:, 1], idx[:, 2]].t()


def test_kernel_offsets_order_matches_dense_weight_flattening():
    off = kernel_offsets(3)
    assert off.shape == (27, 3)
    # flat index k = kx*9 + ky*3 + kz with offset (kx-1, ky-1, kz-1)
    assert off[0].tolist() == [-1, -1, -1]
    assert off[13].tolist() == [0, 0, 0]
    assert off[5].tolist() == [-1, 0, 1]
    assert kernel_offsets(1).tolist() == [[0, 0, 0]]


@pytest.mark.parametrize("algo", ALGOS)
def test_submanifold_equals_dense_conv3d(algo):
    gen = torch.Generator().manual_seed(0)
    d, cin, cout = 9, 3, 4
    idx = _random_sites(d, 150, gen)
    origin = torch.tensor([-5, 3, -11])  # arbitrary (negative) origin: stride 1
    x = torch.randn(len(idx), cin, generator=gen, dtype=DT)
    wd = torch.randn(cout, cin, 3, 3, 3, generator=gen, dtype=DT)
    st = SparseTensor.from_coords(idx + origin, features=x)
    conv = SparseConv3d(cin, cout, 3, stride=1, algo=algo).to(DT)
    with torch.no_grad():
        conv.weight.copy_(_w_conv(wd))
    out = conv(st)
    assert out.stride == 1 and torch.equal(out.coords, st.coords)
    ref = _dense_at(F.conv3d(_scatter_dense(idx, x, d), wd, padding=1), idx)
    torch.testing.assert_close(out.features, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("algo", ALGOS)
def test_submanifold_dilation2_equals_dense(algo):
    gen = torch.Generator().manual_seed(1)
    d = 8
    idx = _random_sites(d, 120, gen)
    x = torch.randn(len(idx), 2, generator=gen, dtype=DT)
    wd = torch.randn(3, 2, 3, 3, 3, generator=gen, dtype=DT)
    st = SparseTensor.from_coords(idx, features=x)
    conv = SparseConv3d(2, 3, 3, stride=1, dilation=2, algo=algo).to(DT)
    with torch.no_grad():
        conv.weight.copy_(_w_conv(wd))
    ref = _dense_at(F.conv3d(_scatter_dense(idx, x, d), wd, padding=2, dilation=2), idx)
    torch.testing.assert_close(conv(st).features, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("f", [2, 3])
def test_strided_equals_dense_conv3d(algo, f):
    """Output site o = floor(c/f)*f reads inputs o + {-1,0,1}: dense conv3d(stride=f,
    padding=1) with the dense origin aligned to a multiple of f."""
    gen = torch.Generator().manual_seed(2 + f)
    d, cin, cout = 10, 2, 3
    idx = _random_sites(d, 200, gen)
    origin = torch.tensor([-2 * f, 0, -3 * f])  # multiple of f: dense grid aligned
    x = torch.randn(len(idx), cin, generator=gen, dtype=DT)
    wd = torch.randn(cout, cin, 3, 3, 3, generator=gen, dtype=DT)
    st = SparseTensor.from_coords(idx + origin, features=x)
    conv = SparseConv3d(cin, cout, 3, stride=f, algo=algo).to(DT)
    with torch.no_grad():
        conv.weight.copy_(_w_conv(wd))
    out = conv(st)
    assert out.stride == f
    oc = out.coords
    assert bool((oc % f == 0).all())
    expect = torch.unique(torch.div(idx + origin, f, rounding_mode="floor") * f, dim=0)
    assert torch.equal(torch.unique(oc, dim=0), expect)
    oidx = (oc - origin) // f
    ref = _dense_at(F.conv3d(_scatter_dense(idx, x, d), wd, stride=f, padding=1), oidx)
    torch.testing.assert_close(out.features, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("algo", ALGOS)
def test_strided_chain_2_then_3_equals_masked_dense(algo):
    """Second conv at tensor stride 2: offsets scale with the input tensor stride."""
    gen = torch.Generator().manual_seed(7)
    d = 12
    idx = _random_sites(d, 300, gen)
    x = torch.randn(len(idx), 2, generator=gen, dtype=DT)
    w1 = torch.randn(3, 2, 3, 3, 3, generator=gen, dtype=DT)
    w2 = torch.randn(2, 3, 3, 3, 3, generator=gen, dtype=DT)
    st = SparseTensor.from_coords(idx, features=x)
    c1 = SparseConv3d(2, 3, 3, stride=2, algo=algo).to(DT)
    c2 = SparseConv3d(3, 2, 3, stride=3, algo=algo).to(DT)
    with torch.no_grad():
        c1.weight.copy_(_w_conv(w1))
        c2.weight.copy_(_w_conv(w2))
    y = c1(st)
    z = c2(y)
    assert z.stride == 6
    d1 = F.conv3d(_scatter_dense(idx, x, d), w1, stride=2, padding=1)
    mask = torch.zeros(d1.shape[2:], dtype=torch.bool)
    yi = y.coords // 2
    mask[yi[:, 0], yi[:, 1], yi[:, 2]] = True
    d2 = F.conv3d(d1 * mask, w2, stride=3, padding=1)
    torch.testing.assert_close(z.features, _dense_at(d2, z.coords // 6), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("f", [2, 3])
def test_transposed_equals_dense_conv_transpose3d(algo, f):
    """Fine site i receives coarse o where i = o + d (d in {-1,0,1}): dense
    conv_transpose3d(stride=f, padding=1) restricted to the known fine sites."""
    gen = torch.Generator().manual_seed(11 + f)
    d, cin, cout = 10, 3, 2
    idx = _random_sites(d, 220, gen)
    origin = torch.tensor([f, -f, 0])
    st = SparseTensor.from_coords(idx + origin, features=torch.ones(len(idx), 1, dtype=DT))
    coarse_mgr_set = st.manager.coordinate_set(f)
    xc = torch.randn(coarse_mgr_set.n, cin, generator=gen, dtype=DT)
    coarse = SparseTensor(xc, f, st.manager)
    wd = torch.randn(cin, cout, 3, 3, 3, generator=gen, dtype=DT)
    tr = SparseConvTranspose3d(cin, cout, 3, stride=f, algo=algo).to(DT)
    with torch.no_grad():
        tr.weight.copy_(_w_convT(wd))
    out = tr(coarse)
    assert out.stride == 1 and out.n == len(idx)
    cidx = (coarse.coords - origin) // f
    dc = (d - 1) // f + 2  # one spare coarse cell so the dense output covers the fine grid
    dense = F.conv_transpose3d(_scatter_dense(cidx, xc, dc), wd, stride=f, padding=1)
    ref = _dense_at(dense, idx)
    torch.testing.assert_close(out.features, ref, rtol=1e-10, atol=1e-10)


def test_transposed_map_is_reversed_strided_map():
    gen = torch.Generator().manual_seed(3)
    idx = _random_sites(9, 150, gen)
    mgr = CoordinateManager(idx)
    down = mgr.kernel_map("down", 1, 2, 3)
    up = mgr.kernel_map("up", 2, 1, 3)
    a = {(int(i), int(o), k) for k, p in enumerate(down.pairs()) if p for i, o in zip(*p)}
    b = {(int(o), int(i), k) for k, p in enumerate(up.pairs()) if p for i, o in zip(*p)}
    # down pairs: (fine in, coarse out, k); up pairs: (coarse in, fine out, k) -> b is
    # (fine, coarse, k): the same set with the same offset index
    assert a == b
    assert down.n_pairs() == up.n_pairs() > 0


@pytest.mark.parametrize("kind", ["sub", "down2", "down3", "up2", "up3"])
@pytest.mark.parametrize("algo", ALGOS)
def test_gradients_match_dense(kind, algo):
    gen = torch.Generator().manual_seed(5)
    d, cin, cout = 7, 2, 3
    idx = _random_sites(d, 90, gen)
    base = SparseTensor.from_coords(idx, features=torch.ones(len(idx), 1, dtype=DT))
    mgr = base.manager
    if kind.startswith("up"):
        f = int(kind[2])
        cset = mgr.coordinate_set(f)
        cidx = cset.coords // f
        xin = torch.randn(cset.n, cin, generator=gen, dtype=DT, requires_grad=True)
        wd = torch.randn(cin, cout, 3, 3, 3, generator=gen, dtype=DT, requires_grad=True)
        w = _w_convT(wd.detach()).requires_grad_(True)
        km = mgr.kernel_map("up", f, 1, 3)
        out = sparse_conv(xin, w, km, algo)
        dc = (d - 1) // f + 2
        dense = F.conv_transpose3d(_scatter_dense(cidx, xin, dc), wd, stride=f, padding=1)
        ref = _dense_at(dense, idx)
        wgrad_ref = lambda: _w_convT(wd.grad)  # noqa: E731
    else:
        f = 1 if kind == "sub" else int(kind[4])
        xin = torch.randn(len(idx), cin, generator=gen, dtype=DT, requires_grad=True)
        wd = torch.randn(cout, cin, 3, 3, 3, generator=gen, dtype=DT, requires_grad=True)
        w = _w_conv(wd.detach()).requires_grad_(True)
        km = mgr.kernel_map("sub", 1, 1, 3) if f == 1 else mgr.kernel_map("down", 1, f, 3)
        out = sparse_conv(xin, w, km, algo)
        dense = F.conv3d(_scatter_dense(idx, xin, d), wd, stride=f, padding=1)
        ref = _dense_at(dense, mgr.coordinate_set(f).coords // f)
        wgrad_ref = lambda: _w_conv(wd.grad)  # noqa: E731
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    g = torch.randn(out.shape, generator=gen, dtype=DT)
    gx, gw = torch.autograd.grad((out * g).sum(), [xin, w])
    (ref * g).sum().backward()
    torch.testing.assert_close(gx, xin.grad, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gw, wgrad_ref(), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("algo", ["scatter", "gather"])  # the custom autograd.Functions
def test_gradcheck(algo):
    gen = torch.Generator().manual_seed(9)
    idx = _random_sites(5, 30, gen)
    mgr = CoordinateManager(idx)
    maps = [mgr.kernel_map(*a) for a in (("sub", 1, 1, 3), ("down", 1, 2, 3), ("up", 2, 1, 3))]
    for km in maps:
        x = torch.randn(km.n_in, 2, generator=gen, dtype=DT, requires_grad=True)
        w = torch.randn(27, 2, 2, generator=gen, dtype=DT, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b: sparse_conv(a, b, km, algo), (x, w))


def test_dense_grid_and_sorted_key_lookups_agree():
    gen = torch.Generator().manual_seed(12)
    idx = _random_sites(14, 700, gen) * torch.tensor([1, 3, 1]) - 17
    batch = torch.randint(0, 3, (700,), generator=gen)
    a = CoordinateManager(idx, batch)
    b = CoordinateManager(idx, batch, dense_grid=False)
    for args in [("sub", 1, 1, 3), ("sub", 1, 1, 3, 2), ("down", 1, 2, 3), ("down", 2, 6, 3),
                 ("sub", 6, 6, 3), ("down", 1, 3, 3), ("up", 6, 2, 3), ("up", 3, 1, 3)]:
        ka, kb = a.kernel_map(*args), b.kernel_map(*args)
        assert torch.equal(ka.nbr, kb.nbr), args
    assert a.coordinate_set(1).grid() is not None
    assert b.coordinate_set(1)._grid is None  # never built


def test_sparse_scene_falls_back_to_sorted_keys():
    far = torch.tensor([[0, 0, 0], [1, 0, 0], [5000, -3000, 700], [5001, -3000, 700]])
    m = CoordinateManager(far)
    km = m.kernel_map("sub", 1, 1, 3)
    assert m.coordinate_set(1).grid() is None  # bounding box far too large for a table
    assert (km.nbr >= 0).sum().item() == 4 + 2 * 1 * 2


def test_kernel_maps_are_cached_and_shared():
    gen = torch.Generator().manual_seed(4)
    st = SparseTensor.from_coords(_random_sites(8, 100, gen))
    m = st.manager
    assert m.kernel_map("sub", 1, 1, 3) is m.kernel_map("sub", 1, 1, 3)
    c1 = SparseConv3d(1, 4, 3)
    c2 = SparseConv3d(4, 4, 3)
    c2(c1(st))
    assert len([k for k in m._maps if k[0] == "sub"]) == 1


def test_batched_equals_separate():
    gen = torch.Generator().manual_seed(6)
    a = _random_sites(8, 120, gen)
    b = _random_sites(8, 90, gen)  # overlapping coordinates, different cloud
    conv = SparseConv3d(3, 4, 3, stride=2).to(DT)
    xa = torch.randn(len(a), 3, generator=gen, dtype=DT)
    xb = torch.randn(len(b), 3, generator=gen, dtype=DT)
    batch = torch.cat([torch.zeros(len(a)), torch.ones(len(b))]).long()
    both = conv(SparseTensor.from_coords(torch.cat([a, b]), torch.cat([xa, xb]), batch=batch))
    ya = conv(SparseTensor.from_coords(a, xa))
    yb = conv(SparseTensor.from_coords(b, xb))
    for y, bi in ((ya, 0), (yb, 1)):
        sel = both.batch == bi
        ref = {tuple(c): f for c, f in zip(y.coords.tolist(), y.features)}
        got = {tuple(c): f for c, f in zip(both.coords[sel].tolist(), both.features[sel])}
        assert ref.keys() == got.keys()
        for k in ref:
            torch.testing.assert_close(got[k], ref[k])


def test_algorithms_agree_and_are_deterministic():
    gen = torch.Generator().manual_seed(8)
    st = SparseTensor.from_coords(_random_sites(12, 600, gen), features=torch.randn(600, 8, generator=gen))
    km = st.manager.kernel_map("sub", 1, 1, 3)
    w = torch.randn(27, 8, 16, generator=gen)
    a1 = sparse_conv(st.features, w, km, "gather")
    a2 = sparse_conv(st.features, w, km, "gather")
    s1 = sparse_conv(st.features, w, km, "scatter")
    s2 = sparse_conv(st.features, w, km, "scatter")
    r1 = sparse_conv(st.features, w, km, "scatter_autograd")
    assert torch.equal(a1, a2) and torch.equal(s1, s2)
    assert torch.equal(s1, r1)  # same forward arithmetic
    torch.testing.assert_close(a1, s1, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="unknown sparse conv algorithm"):
        sparse_conv(st.features, w, km, "nope")


@pytest.mark.parametrize("algo", ALGOS)
def test_bf16_autocast(algo):
    gen = torch.Generator().manual_seed(10)
    st = SparseTensor.from_coords(_random_sites(12, 500, gen), features=torch.randn(500, 16, generator=gen))
    conv = SparseConv3d(16, 32, 3, stride=2, algo=algo)
    ref = conv(st).features
    x = st.features.clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv(st.replace(x)).features
    assert y.dtype == torch.float32  # bf16 GEMM operands, fp32 accumulation and output
    rel = (y.float() - ref).norm() / ref.norm()
    assert 0 < rel < 2e-2
    y.float().sum().backward()
    assert x.grad is not None and x.grad.dtype == torch.float32
    assert conv.weight.grad is not None and conv.weight.grad.dtype == torch.float32


def test_manager_validation():
    with pytest.raises(ValueError, match="duplicate"):
        CoordinateManager(torch.tensor([[0, 0, 0], [0, 0, 0]]))
    with pytest.raises(TypeError):
        CoordinateManager(torch.zeros(3, 3))
    with pytest.raises(ValueError):
        CoordinateManager(torch.zeros(3, 2, dtype=torch.long))
    m = CoordinateManager(torch.tensor([[0, 0, 0], [5, 5, 5]]))
    with pytest.raises(ValueError, match="does not exist"):
        m.kernel_map("up", 4, 2, 3)
    # negative coordinates floor (not truncate) towards the coarse grid
    m = CoordinateManager(torch.tensor([[-1, -2, -3], [1, 2, 3]]))
    assert m.coordinate_set(2).coords.tolist() == [[-2, -2, -4], [0, 2, 2]]


def test_empty_and_1x1():
    st = SparseTensor.from_coords(torch.tensor([[0, 0, 0], [1, 0, 0]]), features=torch.randn(2, 3))
    conv = SparseConv3d(3, 5, kernel_size=1)
    out = conv(st)
    torch.testing.assert_close(out.features, st.features @ conv.weight[0])
