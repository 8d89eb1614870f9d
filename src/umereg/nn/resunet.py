"""The coloring networks: sparse residual U-Nets (reference "ResUNetSmall2").

Architecture (kernel 3 everywhere, BN, ReLU; block = ``ReLU(BN(conv3(x)) + x)``; no conv
bias except the last layer)::

    encoder   conv1 s1  1->32   [1]  BN block        (a level is conv -> BN -> block -> ReLU;
              conv2 s2 32->64   [2]  BN block         the trailing ReLU is a no-op after the
              conv3 s2 64->64   [4]  BN block         block's own ReLU and is not repeated)
              conv4 s2 64->128  [8]  BN block
              conv5 s3 128->256 [24] BN block
    decoder   tr5 s3 256->128 [8]  BN block, cat conv4 (128) -> 256
              tr4 s2 256->128 [4]  BN block, cat conv3 (64)  -> 192
              tr3 s2 192->64  [2]  BN block, cat conv2 (64)  -> 128
              tr2 s2 128->64  [1]  BN block, cat conv1 (32)  -> 96
    head      1x1 96->64, ReLU, 1x1 64->out_dim (+bias), L2-normalise

Tensor strides 1, 2, 4, 8, 24 (MinkowskiEngine convention, see :mod:`umereg.nn.sparse`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .architectures import NETWORKS, ResUNetConfig
from .layers import ResBlock, SparseLinear
from .sparse import SparseConv3d, SparseConvTranspose3d, SparseTensor, cat

__all__ = ["ResUNetConfig", "ResUNet", "NETWORKS", "build_network", "count_parameters"]


class _EncLevel(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, mom: float, algo: str | None):
        super().__init__()
        self.conv = SparseConv3d(cin, cout, 3, stride=stride, bias=False, algo=algo)
        self.norm = nn.BatchNorm1d(cout, momentum=mom)
        self.block = ResBlock(cout, mom, algo)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv(x)
        return self.block(y.replace(self.norm(y.features)))


class _DecLevel(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, mom: float, algo: str | None):
        super().__init__()
        self.conv = SparseConvTranspose3d(cin, cout, 3, stride=stride, bias=False, algo=algo)
        self.norm = nn.BatchNorm1d(cout, momentum=mom)
        self.block = ResBlock(cout, mom, algo)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv(x)
        return self.block(y.replace(self.norm(y.features)))


class ResUNet(nn.Module):
    """Sparse residual U-Net mapping voxels to L2-normalised ``out_dim`` features.

    ``forward(x)`` takes a :class:`SparseTensor` at tensor stride 1, or integer voxel
    coordinates (N, 3) (plus optional ``batch`` (N,)), in which case the input feature
    is the constant 1.  Returns (N, out_dim) float32 rows aligned with the input voxels.
    """

    def __init__(
        self,
        config: ResUNetConfig,
        out_dim: int = 32,
        arch_name: str = "custom",
        algo: str | None = None,
    ):
        super().__init__()
        c = config
        if len(c.enc_channels) != len(c.enc_strides) or len(c.dec_channels) != len(c.enc_channels) - 1:
            raise ValueError("inconsistent ResUNet config")
        if c.enc_strides[0] != 1:
            raise ValueError("conv1 must have stride 1")
        self.config = config
        self.arch_name = arch_name
        self.out_dim = out_dim
        m = c.bn_momentum
        enc = []
        cin = c.in_channels
        for cout, s in zip(c.enc_channels, c.enc_strides):
            enc.append(_EncLevel(cin, cout, s, m, algo))
            cin = cout
        self.encoder = nn.ModuleList(enc)
        dec = []
        L = len(c.enc_channels)
        for j, cout in enumerate(c.dec_channels):
            lvl = L - 1 - j  # the encoder level this transposed conv comes from
            dec.append(_DecLevel(cin, cout, c.enc_strides[lvl], m, algo))
            cin = cout + c.enc_channels[lvl - 1]  # concat skip of the finer level
        self.decoder = nn.ModuleList(dec)
        self.head1 = SparseLinear(cin, c.head_channels, bias=False)
        self.head2 = SparseLinear(c.head_channels, out_dim, bias=True)

    def forward(self, x: SparseTensor | Tensor, batch: Tensor | None = None) -> Tensor:
        if not isinstance(x, SparseTensor):
            dev = next(self.parameters()).device
            x = SparseTensor.from_coords(torch.as_tensor(x), batch=batch, device=dev)
        if x.stride != 1:
            raise ValueError("the network input must be at tensor stride 1")
        if x.C != self.config.in_channels:
            raise ValueError(f"expected {self.config.in_channels} input channels, got {x.C}")
        skips = []
        for lvl in self.encoder:
            x = lvl(x)
            skips.append(x)
        skips.pop()  # the bottleneck output is x itself
        for lvl in self.decoder:
            x = cat([lvl(x), skips.pop()])
        f = torch.relu(self.head1(x).features)
        f = self.head2.forward(x.replace(f)).features
        return F.normalize(f.float(), dim=1)


def build_network(name: str = "resunet_small2", out_dim: int = 32, algo: str | None = None) -> ResUNet:
    """Build a coloring network by architecture name (see :data:`NETWORKS`)."""
    if name not in NETWORKS:
        raise ValueError(f"unknown network {name!r}; available: {sorted(NETWORKS)}")
    if out_dim < 1:
        raise ValueError("out_dim must be >= 1")
    return ResUNet(NETWORKS[name], out_dim=out_dim, arch_name=name, algo=algo)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
