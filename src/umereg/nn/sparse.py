"""Pure-PyTorch sparse 3-D convolution (MinkowskiEngine conventions, CPU and CUDA).

Data model
----------
A :class:`SparseTensor` holds ``features`` (N, C) for N occupied voxels, their integer
coordinates ``coords`` (N, 3) and batch index ``batch`` (N,), at a *tensor stride* ``s``.
Coordinates are always expressed in units of the finest (stride 1) voxel grid, so at
tensor stride ``s`` every coordinate is a multiple of ``s`` (MinkowskiEngine convention).

All tensors derived from one input (through convolutions, norms, concatenation) share one
:class:`CoordinateManager`.  It owns

* one coordinate set per tensor stride (``CoordinateSet``: coords, batch, packed int64
  keys), created on demand by flooring: ``coords_out = floor(coords_in / s_out) * s_out``;
* a cache of kernel maps keyed by ``(kind, stride_in, stride_out, kernel, dilation)`` so
  that every layer with the same geometry (e.g. all stride-1 3x3x3 submanifold convs)
  reuses one map.

Neighbour look-up: keys pack (batch, x, y, z) into one int64 (field widths fitted to the
data span plus a margin, so ``key(c + d) = key(c) + key(d)``).  While the padded bounding
box of a coordinate set is small enough (at most ``max(2**20, 256 N)`` and ``2**24``
cells) a dense int32 index table over the box answers a query with one add and one
gather; otherwise the sorted keys are searched with ``torch.searchsorted``.  On a
30k-voxel LiDAR scan the table is ~5x faster (8 vs 47 ms for the 27 x 29k queries of the
stride-1 map, one thread).  Transposed-conv maps need no look-up at all: they are the
strided-conv maps between the same two sets, inverted.

Kernel maps
-----------
A :class:`KernelMap` is a *neighbour table* ``nbr`` (N_out, K) int64 (K = kernel**3): entry
``nbr[o, k]`` is the row of the input set that output site ``o`` reads through kernel
offset ``k``, or -1.  With offsets ``d_k`` in ``{-r..r}^3`` (r = kernel // 2, x-major
order, the same order as a dense ``conv3d`` weight flattened over (kD, kH, kW)):

* ``sub`` (submanifold, stride 1): outputs = inputs, ``in = out + d_k * s * dilation``;
* ``down`` (strided, factor f): outputs at stride ``s*f`` (floored input coordinates),
  ``in = out + d_k * s_in * dilation``;
* ``up`` (transposed, factor f, onto the known finer set at stride ``s/f``):
  ``out = in + d_k * s_out * dilation``, i.e. ``in = out - d_k * s_out * dilation``.
  The pairs are exactly those of the ``down`` map between the same two sets, reversed.

Each (input, offset) pair feeds at most one output, so the table can be inverted
(``KernelMap.reverse``): that gives the transposed maps and the backward pass of the
``gather`` algorithm.

Convolution algorithms
----------------------
``out[o] = sum_k W_k^T x[nbr[o, k]]`` with ``W`` of shape (K, C_in, C_out).

* ``"scatter"`` (default): gather-GEMM-scatter.  For each offset k, gather the active
  input rows, multiply by ``W_k`` and ``index_add_`` into the output (fp32 accumulator
  under autocast); the centre offset of a submanifold conv is a plain GEMM.  A custom
  ``autograd.Function`` whose backward also works offset by offset into one input-grad
  buffer; measured 1.4x faster for forward+backward than the same forward in plain
  differentiable ops (``"scatter_autograd"``, kept as a reference), whose
  ``index_select`` backward materialises a full-size zero tensor per offset.  Within one
  offset every output (and every input) row occurs at most once, so a scatter never adds
  two values into the same row in one call and the offsets are summed in a fixed order:
  bitwise reproducible on CPU, and on CUDA the atomics of ``index_add_`` never collide
  (reproducible by construction; untested on a GPU here -- ``"gather"`` avoids atomics
  altogether).
* ``"gather"``: implicit GEMM.  Gather the K neighbour rows of every output into one
  (N_out, K*C_in) matrix (missing neighbours read a zero row) and do one GEMM with
  ``W.view(K*C_in, C_out)``.  The backward pass is the same operation with the reversed
  table and transposed weights (grad wrt input) plus one GEMM for the weight gradient:
  gathers and GEMMs only, no scatter-add, deterministic on every device.  Custom
  ``autograd.Function`` (recomputes the gathered matrix in backward instead of storing
  it).  It multiplies the zero rows of missing neighbours too, so it pays K/(mean active
  neighbours) times the FLOPs: 3x for LiDAR-like submanifold maps, ~11x for transposed
  maps, which makes the network 3-6x slower than with ``"scatter"`` on CPU
  (docs/sparse_conv.md).

Both support ``torch.autocast`` (CPU or CUDA, bf16/fp16): inputs and weights are cast to
the autocast dtype for the GEMMs (fp32 accumulation inside each GEMM), the products are
summed over the offsets in fp32 and the conv *returns fp32*, so BatchNorm, residual sums
and concatenations stay in fp32 (casting only the GEMM operands costs little and cut the
mean |bf16 - fp32| of the final features 7x, 0.0077 -> 0.0010, docs/sparse_conv.md).
Gradients come back in the parameters' dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import Tensor, nn

__all__ = [
    "CoordinateManager",
    "CoordinateSet",
    "KernelMap",
    "SparseTensor",
    "SparseConv3d",
    "SparseConvTranspose3d",
    "sparse_conv",
    "kernel_offsets",
    "set_default_algorithm",
    "get_default_algorithm",
]

# Query coordinates may leave the bounding box of the data by at most this many stride-1
# voxels on each side (floor to the coarsest stride + kernel reach); the key packing keeps
# this margin so that an out-of-box query can never alias onto a field of another axis.
_MARGIN = 4096
_DEFAULT_ALGO = "scatter"
_ALGOS = ("scatter", "gather", "scatter_autograd")


def set_default_algorithm(algo: str) -> None:
    """Select the convolution algorithm used when a layer does not name one."""
    global _DEFAULT_ALGO
    if algo not in _ALGOS:
        raise ValueError(f"unknown sparse conv algorithm {algo!r}; expected one of {_ALGOS}")
    _DEFAULT_ALGO = algo


def get_default_algorithm() -> str:
    return _DEFAULT_ALGO


def kernel_offsets(kernel_size: int, device: torch.device | str | None = None) -> Tensor:
    """(K, 3) int64 offsets of a cubic kernel, x-major (matches a dense weight's (kD, kH, kW)
    flattening).  Odd sizes are centred (-r..r); even sizes start at 0 (MinkowskiEngine)."""
    if kernel_size < 1:
        raise ValueError("kernel_size must be >= 1")
    lo = -(kernel_size // 2) if kernel_size % 2 == 1 else 0
    r = torch.arange(lo, lo + kernel_size, device=device, dtype=torch.int64)
    g = torch.meshgrid(r, r, r, indexing="ij")
    return torch.stack([a.reshape(-1) for a in g], dim=1)


# --------------------------------------------------------------------------- coordinates


@dataclass
class CoordinateSet:
    """The occupied sites at one tensor stride."""

    stride: int
    coords: Tensor  # (N, 3) int64, multiples of stride
    batch: Tensor  # (N,) int64
    keys_sorted: Tensor  # (N,) int64 packed keys, ascending
    perm: Tensor | None  # row of each sorted key (None: rows already sorted)
    keys: Tensor  # (N,) int64 packed keys in row order
    _grid: "_DenseGrid | bool | None" = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return int(self.coords.shape[0])

    def lookup(self, query: Tensor) -> Tensor:
        """Row index of each packed key in ``query`` (any shape), -1 where absent."""
        n = self.keys_sorted.numel()
        if n == 0:
            return torch.full_like(query, -1)
        pos = torch.searchsorted(self.keys_sorted, query)
        pos.clamp_(max=n - 1)
        found = self.keys_sorted[pos] == query
        if self.perm is not None:
            pos = self.perm[pos]
        return torch.where(found, pos, torch.full_like(pos, -1))

    def grid(self) -> "_DenseGrid | None":
        """Dense index table over this set's bounding box (None when it would be too big)."""
        if self._grid is False:
            return None
        if self._grid is None:
            self._grid = _DenseGrid.build(self) or False
        return self._grid or None


@dataclass
class _DenseGrid:
    """``table[lin(b, g)]`` = row of the site at grid cell ``g = (c - lo) / stride + PAD``
    of cloud ``b`` (-1 if empty), with ``lin`` row-major over (B, E0, E1, E2).  A neighbour
    query is then one add and one gather (5x faster than ``searchsorted`` on a 30k-voxel
    scan) -- used while the padded box holds at most ``max(2**20, 256 N)`` (and 2**24)
    cells, else the sorted-key path is used."""

    PAD = 4
    lo: Tensor  # (3,) int64
    ext: Tensor  # (3,) int64 padded extent E
    mult: Tensor  # (3,) int64 row-major multipliers of the grid axes
    bmult: int
    table: Tensor  # (B * E0 * E1 * E2,) int32
    lin: Tensor  # (N,) int64 cell of each row

    @staticmethod
    def build(cs: "CoordinateSet") -> "_DenseGrid | None":
        n = cs.n
        if n == 0:
            return None
        s = cs.stride
        lo = cs.coords.min(0).values
        ext = (cs.coords.max(0).values - lo) // s + 1 + 2 * _DenseGrid.PAD
        nb = int(cs.batch.max()) + 1
        e = ext.tolist()
        cells = nb * e[0] * e[1] * e[2]
        if cells > min(2**24, max(2**20, 256 * n)):
            return None
        mult = torch.tensor([e[1] * e[2], e[2], 1], dtype=torch.int64, device=lo.device)
        bmult = e[0] * e[1] * e[2]
        g = (cs.coords - lo) // s + _DenseGrid.PAD
        lin = (g * mult).sum(1) + cs.batch * bmult
        table = torch.full((cells,), -1, dtype=torch.int32, device=lo.device)
        table[lin] = torch.arange(n, dtype=torch.int32, device=lo.device)
        return _DenseGrid(lo, ext, mult, bmult, table, lin)

    def query(self, base: Tensor, batch: Tensor, offs: Tensor, stride: int) -> Tensor | None:
        """Rows at ``base[m] + offs[k]`` (stride-1 units, multiples of ``stride``) as an
        (M, K) table, or None if some query leaves the padded box."""
        g = (base - self.lo) // stride + self.PAD
        d = offs // stride
        if bool(((g.min(0).values + d.min(0).values) < 0).any()) or bool(
            ((g.max(0).values + d.max(0).values) >= self.ext).any()
        ):
            return None
        lin = (g * self.mult).sum(1) + batch * self.bmult
        q = lin.unsqueeze(1) + (d * self.mult).sum(1).unsqueeze(0)
        return self.table[q].long()


class CoordinateManager:
    """Coordinate sets per tensor stride and a kernel-map cache, shared by all
    :class:`SparseTensor` derived from one input."""

    def __init__(self, coords: Tensor, batch: Tensor | None = None, dense_grid: bool = True):
        self.dense_grid = dense_grid  # False: always use the sorted-key (searchsorted) path
        if coords.ndim != 2 or coords.shape[1] != 3:
            raise ValueError(f"coords must have shape (N, 3), got {tuple(coords.shape)}")
        if coords.is_floating_point():
            raise TypeError("coords must be an integer tensor (voxel indices)")
        coords = coords.to(torch.int64)
        n = coords.shape[0]
        if batch is None:
            batch = torch.zeros(n, dtype=torch.int64, device=coords.device)
        else:
            batch = batch.to(device=coords.device, dtype=torch.int64).reshape(-1)
            if batch.numel() != n:
                raise ValueError("batch must have one entry per coordinate row")
        self.device = coords.device
        if n > 0:
            lo = coords.min(0).values
            hi = coords.max(0).values
            bmax = int(batch.max())
            if int(batch.min()) < 0:
                raise ValueError("batch indices must be >= 0")
        else:
            lo = hi = torch.zeros(3, dtype=torch.int64, device=coords.device)
            bmax = 0
        # Packed key: batch | x | y | z with per-axis widths fitted to the data span.
        self._origin = (lo - _MARGIN).to(torch.int64)
        span = (hi - lo + 2 * _MARGIN + 1).tolist()
        bits = [max(1, int(math.ceil(math.log2(max(s, 2))))) for s in span]
        bbits = max(1, int(math.ceil(math.log2(bmax + 2))))
        if sum(bits) + bbits > 63:
            raise ValueError(
                f"voxel coordinate span {span} with {bmax + 1} batch entries does not fit a "
                "64-bit key; use a coarser voxel size or crop the cloud"
            )
        self._bshift = sum(bits)
        self._mult = torch.tensor(
            [1 << (bits[1] + bits[2]), 1 << bits[2], 1], dtype=torch.int64, device=coords.device
        )
        self._sets: dict[int, CoordinateSet] = {}
        self._maps: dict[tuple, KernelMap] = {}
        keys = self.pack(coords, batch)
        order = torch.argsort(keys)
        perm = None if bool((order == torch.arange(n, device=order.device)).all()) else order
        ks = keys[order]
        if n > 1 and bool((ks[1:] == ks[:-1]).any()):
            raise ValueError("duplicate (batch, coordinate) rows: voxelise first")
        self._sets[1] = CoordinateSet(1, coords, batch, ks, perm, keys)

    # ---- keys
    def pack(self, coords: Tensor, batch: Tensor) -> Tensor:
        c = coords - self._origin
        return (c * self._mult).sum(1) + (batch << self._bshift)

    def pack_delta(self, offsets: Tensor) -> Tensor:
        """Key increment of a coordinate offset (linear packing; valid within the margin)."""
        return (offsets.to(torch.int64) * self._mult).sum(-1)

    # ---- coordinate sets
    def coordinate_set(self, stride: int) -> CoordinateSet:
        cs = self._sets.get(stride)
        if cs is not None:
            return cs
        if stride < 1:
            raise ValueError("tensor stride must be >= 1")
        if stride > _MARGIN // 4:
            raise ValueError(f"tensor stride {stride} too large (max {_MARGIN // 4})")
        base = self._sets[1]
        c = torch.div(base.coords, stride, rounding_mode="floor") * stride
        keys = self.pack(c, base.batch)
        uk, first = _unique_first(keys)
        cs = CoordinateSet(stride, c[first], base.batch[first], uk, None, uk)
        self._sets[stride] = cs
        return cs

    def has_stride(self, stride: int) -> bool:
        return stride in self._sets

    # ---- kernel maps
    def kernel_map(
        self, kind: str, stride_in: int, stride_out: int, kernel_size: int, dilation: int = 1
    ) -> "KernelMap":
        key = (kind, stride_in, stride_out, kernel_size, dilation)
        km = self._maps.get(key)
        if km is not None:
            return km
        offs = kernel_offsets(kernel_size, self.device)
        center = None
        if kind == "sub":
            if stride_in != stride_out:
                raise ValueError("submanifold conv keeps the stride")
            src = dst = self.coordinate_set(stride_in)
            if kernel_size % 2 == 1:
                center = int((offs.abs().sum(1) == 0).nonzero().item())
            if kernel_size == 1:
                nbr = torch.arange(dst.n, device=self.device).unsqueeze(1)
            else:
                nbr = self._neighbours(src, dst, offs * (stride_in * dilation), stride_in)
        elif kind == "down":
            if stride_out % stride_in != 0 or stride_out <= stride_in:
                raise ValueError("strided conv: stride_out must be a multiple > stride_in")
            src = self.coordinate_set(stride_in)
            dst = self.coordinate_set(stride_out)
            nbr = self._neighbours(src, dst, offs * (stride_in * dilation), stride_out)
        elif kind == "up":
            if stride_in % stride_out != 0 or stride_in <= stride_out:
                raise ValueError("transposed conv: stride_in must be a multiple > stride_out")
            if stride_out not in self._sets:
                raise ValueError(
                    f"transposed conv onto tensor stride {stride_out}: that coordinate set does "
                    "not exist (only up-sampling onto a known finer set is supported)"
                )
            # The pairs of the strided conv fine -> coarse, reversed: no look-ups needed.
            down = self.kernel_map("down", stride_out, stride_in, kernel_size, dilation)
            src = self.coordinate_set(stride_in)
            dst = self._sets[stride_out]
            nbr = down.reverse()
        else:
            raise ValueError(f"unknown kernel map kind {kind!r}")
        km = KernelMap(nbr=nbr, n_in=src.n, n_out=dst.n, center=center)
        self._maps[key] = km
        return km

    def _neighbours(
        self, src: CoordinateSet, dst: CoordinateSet, offs: Tensor, reach_stride: int
    ) -> Tensor:
        """(N_dst, K): row of ``src`` at ``dst.coords + offs[k]`` or -1."""
        if int(offs.abs().max()) + reach_stride >= _MARGIN:
            raise ValueError("kernel reach exceeds the coordinate key margin")
        grid = src.grid() if self.dense_grid else None
        if grid is not None:
            nbr = grid.query(dst.coords, dst.batch, offs, src.stride)
            if nbr is not None:
                return nbr
        delta = self.pack_delta(offs)
        return src.lookup(dst.keys.unsqueeze(1) + delta.unsqueeze(0))


def _unique_first(keys: Tensor) -> tuple[Tensor, Tensor]:
    """Sorted unique keys and, for each, the smallest row index holding it."""
    uk, inv = torch.unique(keys, sorted=True, return_inverse=True)
    n = keys.numel()
    first = torch.full((uk.numel(),), n, dtype=torch.int64, device=keys.device)
    first.scatter_reduce_(0, inv, torch.arange(n, device=keys.device), reduce="amin")
    return uk, first


@dataclass
class KernelMap:
    """Neighbour table of one (input set, output set, kernel) geometry; see module doc."""

    nbr: Tensor  # (N_out, K) int64, -1 = no neighbour
    n_in: int
    n_out: int
    center: int | None = None  # offset index that is the identity map (submanifold)
    _filled: Tensor | None = field(default=None, repr=False)
    _rev_filled: Tensor | None = field(default=None, repr=False)
    _pairs: list | None = field(default=None, repr=False)

    @property
    def volume(self) -> int:
        return int(self.nbr.shape[1])

    def filled(self) -> Tensor:
        """Flattened table with -1 replaced by ``n_in`` (the zero pad row)."""
        if self._filled is None:
            t = torch.where(self.nbr < 0, torch.full_like(self.nbr, self.n_in), self.nbr)
            self._filled = t.reshape(-1).contiguous()
        return self._filled

    def reverse(self) -> Tensor:
        """(N_in, K) table: ``rev[i, k] = o`` iff ``nbr[o, k] = i`` (else -1)."""
        k = self.volume
        rev = torch.full((self.n_in, k), -1, dtype=torch.int64, device=self.nbr.device)
        valid = self.nbr >= 0
        o, kk = valid.nonzero(as_tuple=True)
        rev[self.nbr[o, kk], kk] = o
        return rev

    def reverse_filled(self) -> Tensor:
        if self._rev_filled is None:
            r = self.reverse()
            self._rev_filled = torch.where(r < 0, torch.full_like(r, self.n_out), r).reshape(-1)
        return self._rev_filled

    def pairs(self) -> list[tuple[Tensor, Tensor] | None]:
        """Per offset (in_rows, out_rows) -- out_rows ascending -- or None where the offset
        has no pair."""
        if self._pairs is None:
            flat = self.nbr.t().reshape(-1)  # offset-major copy
            valid = flat >= 0
            idx = valid.nonzero().squeeze(1)  # sorted by offset, then output row
            i = flat[idx]
            o = idx % max(self.n_out, 1)
            counts = valid.view(self.volume, self.n_out).sum(1).tolist()
            ii, oo = torch.split(i, counts), torch.split(o, counts)
            self._pairs = [(a, b) if c else None for a, b, c in zip(ii, oo, counts)]
        return self._pairs

    def n_pairs(self) -> int:
        return int((self.nbr >= 0).sum())


# --------------------------------------------------------------------------- tensor


class SparseTensor:
    """Features on occupied voxels at one tensor stride (see module doc)."""

    __slots__ = ("features", "stride", "manager")

    def __init__(self, features: Tensor, stride: int, manager: CoordinateManager):
        cs = manager.coordinate_set(stride)
        if features.ndim != 2 or features.shape[0] != cs.n:
            raise ValueError(
                f"features must be (N={cs.n}, C) for tensor stride {stride}, "
                f"got {tuple(features.shape)}"
            )
        self.features = features
        self.stride = int(stride)
        self.manager = manager

    @classmethod
    def from_coords(
        cls,
        coords: Tensor,
        features: Tensor | None = None,
        batch: Tensor | None = None,
        device: torch.device | str | None = None,
    ) -> "SparseTensor":
        """Stride-1 tensor on ``coords`` (N, 3) int; features default to a constant 1."""
        coords = torch.as_tensor(coords)
        if device is not None:
            coords = coords.to(device)
        if batch is not None:
            batch = torch.as_tensor(batch).to(coords.device)
        mgr = CoordinateManager(coords, batch)
        if features is None:
            features = torch.ones(coords.shape[0], 1, device=coords.device)
        else:
            features = torch.as_tensor(features).to(coords.device)
        return cls(features, 1, mgr)

    @property
    def coords(self) -> Tensor:
        return self.manager.coordinate_set(self.stride).coords

    @property
    def batch(self) -> Tensor:
        return self.manager.coordinate_set(self.stride).batch

    @property
    def n(self) -> int:
        return int(self.features.shape[0])

    @property
    def C(self) -> int:  # noqa: N802
        return int(self.features.shape[1])

    def replace(self, features: Tensor) -> "SparseTensor":
        return SparseTensor(features, self.stride, self.manager)

    def __repr__(self) -> str:
        return f"SparseTensor(n={self.n}, C={self.C}, stride={self.stride})"


# --------------------------------------------------------------------------- conv ops


def _compute_dtype(x: Tensor, w: Tensor) -> torch.dtype:
    dev = x.device.type
    if torch.is_autocast_enabled(dev):
        return torch.get_autocast_dtype(dev)
    return torch.promote_types(x.dtype, w.dtype)


def _acc_dtype(cdt: torch.dtype) -> torch.dtype:
    return torch.float32 if cdt in (torch.bfloat16, torch.float16) else cdt


def _gather_rows(x: Tensor, idx_filled: Tensor, rows: int) -> Tensor:
    """(rows, K*C): rows of x (plus a zero row at index len(x)) picked by idx_filled."""
    xp = torch.cat([x, x.new_zeros(1, x.shape[1])], 0)
    return xp.index_select(0, idx_filled).view(rows, -1)


class _ImplicitGemm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, km: KernelMap):  # type: ignore[override]
        cdt = _compute_dtype(x, weight)
        k, cin, cout = weight.shape
        with torch.autocast(x.device.type, enabled=False):
            g = _gather_rows(x.to(cdt), km.filled(), km.n_out)
            out = (g @ weight.to(cdt).reshape(k * cin, cout)).to(_acc_dtype(cdt))
        ctx.save_for_backward(x, weight)
        ctx.km = km
        ctx.cdt = cdt
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        x, weight = ctx.saved_tensors
        km: KernelMap = ctx.km
        cdt = ctx.cdt
        k, cin, cout = weight.shape
        gx = gw = None
        with torch.autocast(grad_out.device.type, enabled=False):
            go = grad_out.to(cdt).contiguous()
            if ctx.needs_input_grad[0]:
                gr = _gather_rows(go, km.reverse_filled(), km.n_in)
                wt = weight.to(cdt).transpose(1, 2).reshape(k * cout, cin)
                gx = (gr @ wt).to(x.dtype)
            if ctx.needs_input_grad[1]:
                g = _gather_rows(x.to(cdt), km.filled(), km.n_out)
                gw = (g.t() @ go).view(k, cin, cout).to(weight.dtype)
        return gx, gw, None


class _ScatterConv(torch.autograd.Function):
    """Per-offset gather-GEMM-scatter with a hand-written backward.

    Same forward as :func:`_scatter_conv`; the backward works offset by offset too
    (gather grad rows, GEMM with ``W_k^T``, ``index_add_`` into one input-grad buffer;
    weight grad from a re-gathered input chunk), instead of autograd's one full-size
    zero tensor per offset for the ``index_select`` backward plus the stored chunks."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, km: KernelMap):  # type: ignore[override]
        cdt = _compute_dtype(x, weight)
        with torch.autocast(x.device.type, enabled=False):
            out = _scatter_conv(x.to(cdt), weight.to(cdt), km)
        ctx.save_for_backward(x, weight)
        ctx.km = km
        ctx.cdt = cdt
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        x, weight = ctx.saved_tensors
        km: KernelMap = ctx.km
        cdt = ctx.cdt
        acc = _acc_dtype(cdt)
        c = km.center
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gx = gw = None
        with torch.autocast(grad_out.device.type, enabled=False):
            go = grad_out.to(cdt)
            wc = weight.to(cdt)
            xc = x.to(cdt) if need_w else None
            if need_x:
                if c is not None:
                    gx = (go @ wc[c].t()).to(acc)
                else:
                    gx = x.new_zeros(km.n_in, weight.shape[1], dtype=acc)
            if need_w:
                gw = torch.zeros_like(weight, dtype=acc)
                if c is not None:
                    gw[c] = (xc.t() @ go).to(acc)
            for k, pr in enumerate(km.pairs()):
                if pr is None or k == c:
                    continue
                i, o = pr
                g = go.index_select(0, o)
                if need_x:
                    gx.index_add_(0, i, (g @ wc[k].t()).to(acc))
                if need_w:
                    gw[k] = (xc.index_select(0, i).t() @ g).to(acc)
        if gx is not None:
            gx = gx.to(x.dtype)
        if gw is not None:
            gw = gw.to(weight.dtype)
        return gx, gw, None


def _scatter_conv(x: Tensor, weight: Tensor, km: KernelMap) -> Tensor:
    cdt = _compute_dtype(x, weight)
    acc = _acc_dtype(cdt)
    xc = x.to(cdt)
    wc = weight.to(cdt)
    out = None
    if km.center is not None:
        out = (xc @ wc[km.center]).to(acc)
    if out is None:
        out = x.new_zeros(km.n_out, weight.shape[2], dtype=acc)
    for k, pr in enumerate(km.pairs()):
        if pr is None or k == km.center:
            continue
        i, o = pr
        out.index_add_(0, o, (xc.index_select(0, i) @ wc[k]).to(acc))
    return out


def sparse_conv(x: Tensor, weight: Tensor, km: KernelMap, algo: str | None = None) -> Tensor:
    """Apply a kernel map: ``out[o] = sum_k x[nbr[o,k]] @ weight[k]``; weight (K, C_in, C_out)."""
    algo = algo or _DEFAULT_ALGO
    if weight.ndim != 3 or weight.shape[0] != km.volume or weight.shape[1] != x.shape[1]:
        raise ValueError(
            f"weight {tuple(weight.shape)} does not match kernel volume {km.volume} and "
            f"{x.shape[1]} input channels"
        )
    if km.n_out == 0:
        return x.new_zeros(0, weight.shape[2], dtype=_acc_dtype(_compute_dtype(x, weight)))
    if algo == "gather":
        return _ImplicitGemm.apply(x, weight, km)
    if algo == "scatter":
        return _ScatterConv.apply(x, weight, km)
    if algo == "scatter_autograd":
        return _scatter_conv(x, weight, km)
    raise ValueError(f"unknown sparse conv algorithm {algo!r}; expected one of {_ALGOS}")


# --------------------------------------------------------------------------- modules


class _ConvBase(nn.Module):
    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        dilation: int = 1,
        bias: bool = False,
        algo: str | None = None,
    ):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.stride = stride
        self.dilation = dilation
        self.algo = algo
        vol = kernel_size**3
        self.weight = nn.Parameter(torch.empty(vol, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Kaiming normal, fan_out mode (what FCGF-style nets use for Minkowski kernels).
        fan_out = self.weight.shape[0] * self.out_channels
        nn.init.normal_(self.weight, 0.0, math.sqrt(2.0 / fan_out))
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def _apply_map(self, x: SparseTensor, km: KernelMap, stride_out: int) -> SparseTensor:
        f = sparse_conv(x.features, self.weight, km, self.algo)
        if self.bias is not None:
            f = f + self.bias.to(f.dtype)
        return SparseTensor(f, stride_out, x.manager)

    def extra_repr(self) -> str:
        s = (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}"
        )
        if self.dilation != 1:
            s += f", dilation={self.dilation}"
        if self.bias is None:
            s += ", bias=False"
        return s


class SparseConv3d(_ConvBase):
    """Sparse conv.  ``stride == 1``: submanifold (outputs on the input sites);
    ``stride > 1``: outputs on ``floor(c / (s_in*stride)) * (s_in*stride)``."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.stride == 1:
            km = x.manager.kernel_map("sub", x.stride, x.stride, self.kernel_size, self.dilation)
            return self._apply_map(x, km, x.stride)
        so = x.stride * self.stride
        km = x.manager.kernel_map("down", x.stride, so, self.kernel_size, self.dilation)
        return self._apply_map(x, km, so)


class SparseConvTranspose3d(_ConvBase):
    """Transposed sparse conv from tensor stride ``s`` onto the existing set at ``s/stride``."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.stride < 2:
            raise ValueError("SparseConvTranspose3d needs stride >= 2 (use SparseConv3d)")

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.stride % self.stride != 0:
            raise ValueError(f"tensor stride {x.stride} is not divisible by {self.stride}")
        so = x.stride // self.stride
        km = x.manager.kernel_map("up", x.stride, so, self.kernel_size, self.dilation)
        return self._apply_map(x, km, so)


def cat(tensors: Sequence[SparseTensor]) -> SparseTensor:
    """Channel concatenation of sparse tensors on the same sites (dtypes promoted)."""
    t0 = tensors[0]
    for t in tensors[1:]:
        if t.manager is not t0.manager or t.stride != t0.stride:
            raise ValueError("cat needs tensors on the same coordinate set")
    dt = t0.features.dtype
    for t in tensors[1:]:
        dt = torch.promote_types(dt, t.features.dtype)
    return t0.replace(torch.cat([t.features.to(dt) for t in tensors], dim=1))
