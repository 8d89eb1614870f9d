"""Point-wise layers on :class:`~umereg.nn.sparse.SparseTensor` and the residual block."""

from __future__ import annotations

import torch
from torch import nn

from .sparse import SparseConv3d, SparseTensor

__all__ = ["SparseBatchNorm", "SparseReLU", "SparseLinear", "ResBlock"]


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the active sites (all rows of all clouds in the batch)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.features))


class SparseReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu(x.features))


class SparseLinear(nn.Linear):
    """A 1x1x1 sparse conv (geometry unchanged) is a Linear layer on the features."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.features))


class ResBlock(nn.Module):
    """One residual conv: ``ReLU(BN(conv3x3x3(x)) + x)`` (submanifold, no conv bias)."""

    def __init__(self, channels: int, bn_momentum: float = 0.1, algo: str | None = None):
        super().__init__()
        self.conv = SparseConv3d(channels, channels, 3, stride=1, bias=False, algo=algo)
        self.norm = nn.BatchNorm1d(channels, momentum=bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.norm(self.conv(x).features)
        xf = x.features
        if xf.dtype != y.dtype:
            dt = torch.promote_types(xf.dtype, y.dtype)
            xf, y = xf.to(dt), y.to(dt)
        return x.replace(torch.relu(y + xf))
