"""Inference of the coloring networks without torch: fused numba sparse convolutions.

The same function as :class:`umereg.nn.resunet.ResUNet` in eval mode (same kernel maps,
MinkowskiEngine conventions of :mod:`umereg.nn.sparse`), for the CPU and for inference only:

* every BatchNorm (eval: fixed statistics) is folded into the convolution before it
  (``W'_k = W_k * s``, ``b' = beta - mean * s``, ``s = gamma / sqrt(var + eps)``), and the
  residual sum and ReLU of a block are fused into its convolution's output loop, so a level
  is two passes over its voxels instead of torch's gather / GEMM / ``index_add_`` per kernel
  offset plus separate BatchNorm, add and ReLU passes;
* a convolution reads its neighbour table row by row (output-stationary: every output row
  is written once, the offsets summed in a fixed order), skipping the zero inputs that the
  ReLUs leave -- deterministic, and ``nogil`` so that two clouds run at once in two threads;
* neighbour tables come from one open-addressing hash table per tensor stride.

On a KITTI scan (36 k voxels, half-width network, one thread) this takes about half the
time of the torch forward and needs no ``import torch`` (~1 s of a command's start-up);
``tests/test_nn_numba.py`` checks it against the torch network. The torch path stays for
training, CUDA and bf16.
"""

from __future__ import annotations

import os
from typing import Any

import numba as nb
import numpy as np

from ..errors import InputError
from ..geometry import hash_slot, hash_table
from .architectures import NETWORKS, ResUNetConfig
from .voxels import voxelize
from .weights_file import read_weights

__all__ = ["NumbaResUNet", "features_for_points_numba"]

_BN_EPS = 1e-5  # torch.nn.BatchNorm1d's default, used by every norm of ResUNet


def _offsets(kernel_size: int = 3) -> np.ndarray:
    """(K, 3) x-major offsets -r..r (the order of the weights' first axis)."""
    r = np.arange(-(kernel_size // 2), kernel_size // 2 + 1, dtype=np.int64)
    g = np.meshgrid(r, r, r, indexing="ij")
    return np.stack([a.reshape(-1) for a in g], 1)


# --------------------------------------------------------------------------- numba kernels


@nb.njit(cache=True, nogil=True)
def _neighbours(query, offs, lo, hi, mult, tkeys, tvals):
    """(M, K) int32: row of the set holding ``query[m] + offs[k]``, or -1.

    Coordinates are relative to the key origin (key = sum(c * mult)); ``lo`` / ``hi``: the
    set's bounding box (queries outside it are absent); ``tkeys`` / ``tvals``: its hash table."""
    m = query.shape[0]
    k = offs.shape[0]
    mask = tkeys.shape[0] - 1
    out = np.full((m, k), -1, np.int32)
    for i in range(m):
        for j in range(k):
            key = np.int64(0)
            inside = True
            for a in range(3):
                c = query[i, a] + offs[j, a]
                if c < lo[a] or c > hi[a]:
                    inside = False
                    break
                key += c * mult[a]
            if not inside:
                continue
            s = hash_slot(key, mask)
            while True:
                tk = tkeys[s]
                if tk == key:
                    out[i, j] = tvals[s]
                    break
                if tk == -1:
                    break
                s = (s + 1) & mask
    return out


@nb.njit(cache=True, nogil=True, fastmath=True)
def _conv(x, nbr, w, bias, residual, relu):
    """``out[o] = bias + sum_k x[nbr[o, k]] @ w[k]`` (+ ``residual[o]``) (then ReLU).

    ``residual`` with 0 rows: none. Output-stationary; zero inputs are skipped."""
    n_out, kk = nbr.shape
    cin = x.shape[1]
    cout = w.shape[2]
    out = np.empty((n_out, cout), np.float32)
    acc = np.empty(cout, np.float32)
    has_res = residual.shape[0] == n_out
    for o in range(n_out):
        for d in range(cout):
            acc[d] = bias[d]
        for k in range(kk):
            i = nbr[o, k]
            if i < 0:
                continue
            for c in range(cin):
                v = x[i, c]
                if v == 0.0:
                    continue
                for d in range(cout):
                    acc[d] += v * w[k, c, d]
        if has_res:
            for d in range(cout):
                acc[d] += residual[o, d]
        if relu:
            for d in range(cout):
                out[o, d] = acc[d] if acc[d] > 0.0 else 0.0
        else:
            for d in range(cout):
                out[o, d] = acc[d]
    return out


@nb.njit(cache=True, nogil=True)
def _mirror_half(nbr):
    """Complete a submanifold table whose offsets ``k < K // 2`` are filled: the offsets are
    symmetric (``d[K-1-k] = -d[k]``), so ``nbr[o, k] = i`` iff ``nbr[i, K-1-k] = o``; the
    centre offset is the site itself."""
    n, kk = nbr.shape
    c = kk // 2
    for o in range(n):
        nbr[o, c] = o
        for k in range(c):
            i = nbr[o, k]
            if i >= 0:
                nbr[i, kk - 1 - k] = o


@nb.njit(cache=True, nogil=True)
def _invert(down, n_fine):
    """The transposed conv's table from the strided conv's between the same two sets:
    ``up[i, k] = o`` iff ``down[o, k] = i``."""
    n, kk = down.shape
    up = np.full((n_fine, kk), -1, np.int32)
    for o in range(n):
        for k in range(kk):
            i = down[o, k]
            if i >= 0:
                up[i, k] = o
    return up


# --------------------------------------------------------------------------- coordinates


class _Coordinates:
    """The occupied sites per tensor stride of one input (stride 1 in input row order,
    coarser strides sorted), with their hash tables and a cache of neighbour tables."""

    def __init__(self, coords: np.ndarray):
        c = np.ascontiguousarray(coords, dtype=np.int64)
        self.lo = c.min(0) - 64  # room for floor() and the kernels' reach at every stride
        self.hi = c.max(0) + 64
        span = self.hi - self.lo + 1
        if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:
            raise InputError("voxel coordinate span too large for the network's keys: crop the cloud")
        self.mult = np.array([span[1] * span[2], span[2], 1], np.int64)
        self._sets: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self._maps: dict[tuple, np.ndarray] = {}
        self._add(1, c)

    def _key(self, c: np.ndarray) -> np.ndarray:
        return ((c - self.lo) * self.mult).sum(1)

    def _add(self, stride: int, c: np.ndarray) -> None:
        tk, tv = hash_table(self._key(c))
        self._sets[stride] = (c, c.min(0), c.max(0), tk, tv)

    def coords(self, stride: int) -> np.ndarray:
        if stride not in self._sets:
            base = self._sets[1][0]
            c = np.floor_divide(base, stride) * stride
            keys = self._key(c)
            _, first = np.unique(keys, return_index=True)
            self._add(stride, np.ascontiguousarray(c[first]))
        return self._sets[stride][0]

    def n(self, stride: int) -> int:
        return int(self.coords(stride).shape[0])

    def table(self, kind: str, stride_in: int, stride_out: int) -> np.ndarray:
        """Neighbour table (N_out, 27) of a 3x3x3 conv (``sub``, ``down`` or ``up``)."""
        key = (kind, stride_in, stride_out)
        t = self._maps.get(key)
        if t is not None:
            return t
        d = _offsets(3)
        if kind == "sub":  # in = out + d * s: look up half the offsets, mirror the rest
            query = self.coords(stride_in)
            _, lo, hi, tk, tv = self._sets[stride_in]
            h = len(d) // 2
            t = np.full((len(query), len(d)), -1, np.int32)
            t[:, :h] = _neighbours(query - self.lo, np.ascontiguousarray(d[:h] * stride_in), lo - self.lo,
                                   hi - self.lo, self.mult, tk, tv)
            _mirror_half(t)
        elif kind == "down":  # in = out + d * s_in, outputs at s_out
            query = self.coords(stride_out)
            self.coords(stride_in)
            _, lo, hi, tk, tv = self._sets[stride_in]
            t = _neighbours(query - self.lo, np.ascontiguousarray(d * stride_in), lo - self.lo, hi - self.lo,
                            self.mult, tk, tv)
        elif kind == "up":  # the strided conv's pairs reversed (in = out - d * s_out): no look-ups
            t = _invert(self.table("down", stride_out, stride_in), self.n(stride_out))
        else:  # pragma: no cover - internal
            raise ValueError(kind)
        self._maps[key] = t
        return t


# --------------------------------------------------------------------------- network


def _fold_bn(w: np.ndarray, sd: dict[str, np.ndarray], prefix: str) -> tuple[np.ndarray, np.ndarray]:
    g = sd[prefix + ".weight"].astype(np.float64)
    b = sd[prefix + ".bias"].astype(np.float64)
    mean = sd[prefix + ".running_mean"].astype(np.float64)
    var = sd[prefix + ".running_var"].astype(np.float64)
    s = g / np.sqrt(var + _BN_EPS)
    wf = (w.astype(np.float64) * s[None, None, :]).astype(np.float32)
    return np.ascontiguousarray(wf), (b - mean * s).astype(np.float32)


class NumbaResUNet:
    """A :class:`~umereg.nn.resunet.ResUNet` in eval mode, run by numba kernels.

    ``net(coords)`` maps integer voxel coordinates (V, 3) to L2-normalised (V, out_dim)
    float32 features, like ``ResUNet.forward(coords)``."""

    def __init__(self, state_dict: dict[str, np.ndarray], arch: str, out_dim: int = 32):
        if arch not in NETWORKS:
            raise InputError(f"unknown network architecture {arch!r}")
        cfg: ResUNetConfig = NETWORKS[arch]
        self.arch_name = arch
        self.config = cfg
        self.out_dim = int(out_dim)
        sd = state_dict
        try:
            # a level = conv + BN, then the residual block's conv + BN (both folded)
            level = lambda p: (_fold_bn(sd[p + ".conv.weight"], sd, p + ".norm"),  # noqa: E731
                               _fold_bn(sd[p + ".block.conv.weight"], sd, p + ".block.norm"))
            self._enc = [level(f"encoder.{i}") for i in range(len(cfg.enc_channels))]
            self._dec = [level(f"decoder.{j}") for j in range(len(cfg.dec_channels))]
            self._head1 = np.ascontiguousarray(sd["head1.weight"].astype(np.float32).T)
            self._head2 = np.ascontiguousarray(sd["head2.weight"].astype(np.float32).T)
            self._head2_bias = sd["head2.bias"].astype(np.float32)
        except KeyError as e:
            raise InputError(f"weights do not match architecture {arch!r}: missing {e}") from e
        if self._head2.shape[1] != self.out_dim:
            raise InputError(f"weights give {self._head2.shape[1]} features, meta says {self.out_dim}")
        self._no_residual = np.zeros((0, 1), np.float32)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> tuple["NumbaResUNet", dict[str, Any]]:
        """``(network, meta)`` from a file written by :func:`umereg.nn.save_weights`."""
        sd, meta = read_weights(path)
        arch = meta.get("arch")
        if arch not in NETWORKS:
            raise InputError(f"{path}: unknown network architecture {arch!r}")
        return cls(sd, arch, int(meta.get("out_dim", 32))), meta

    def _level(self, x, conv, block, nbr_conv, nbr_block) -> np.ndarray:
        (w, b), (wb, bb) = conv, block
        if x.shape[1] != w.shape[1]:  # pragma: no cover - guarded by the architecture
            raise ValueError("channel mismatch")
        y = _conv(x, nbr_conv, w, b, self._no_residual, False)  # conv + BN
        return _conv(y, nbr_block, wb, bb, y, True)  # ReLU(BN(conv(y)) + y)

    def __call__(self, coords: np.ndarray) -> np.ndarray:
        c = np.asarray(coords)
        if c.ndim != 2 or c.shape[1] != 3:
            raise InputError(f"coords must have shape (N, 3), got {c.shape}")
        if c.shape[0] == 0:
            return np.zeros((0, self.out_dim), np.float32)
        cm = _Coordinates(c)
        cfg = self.config
        x = np.ones((c.shape[0], cfg.in_channels), np.float32)
        s = 1
        skips = []
        for (conv, block), f in zip(self._enc, cfg.enc_strides):
            if f == 1:
                nbr = cm.table("sub", s, s)
            else:
                nbr = cm.table("down", s, s * f)
                s *= f
            x = self._level(x, conv, block, nbr, cm.table("sub", s, s))
            skips.append(x)
        skips.pop()
        n_enc = len(cfg.enc_strides)
        for j, (conv, block) in enumerate(self._dec):
            so = s // cfg.enc_strides[n_enc - 1 - j]
            x = self._level(x, conv, block, cm.table("up", s, so), cm.table("sub", so, so))
            s = so
            x = np.concatenate([x, skips.pop()], axis=1)
        f = np.maximum(x @ self._head1, 0.0)
        f = f @ self._head2 + self._head2_bias
        norm = np.linalg.norm(f, axis=1, keepdims=True)
        return (f / np.maximum(norm, 1e-12)).astype(np.float32)


def features_for_points_numba(net: NumbaResUNet, points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Per-point features (N, out_dim): voxelise, run ``net``, give each point its voxel's."""
    coords, p2v = voxelize(points, voxel_size)
    if coords.shape[0] == 0:
        return np.zeros((0, net.out_dim), np.float32)
    return np.ascontiguousarray(net(coords)[p2v], dtype=np.float32)
