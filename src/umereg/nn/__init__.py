"""Learned voxel coloring: a pure-PyTorch sparse 3-D conv backend and the ResUNet networks.

See ``docs/sparse_conv.md`` for conventions, verification against dense convolutions and
timings.
"""

from .inference import (
    bf16_supported,
    features_for_points,
    load_weights,
    save_weights,
    voxelize,
)
from .layers import ResBlock, SparseBatchNorm, SparseLinear, SparseReLU
from .resunet import NETWORKS, ResUNet, ResUNetConfig, build_network, count_parameters
from .sparse import (
    CoordinateManager,
    KernelMap,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    cat,
    get_default_algorithm,
    kernel_offsets,
    set_default_algorithm,
    sparse_conv,
)

__all__ = [
    "NETWORKS",
    "CoordinateManager",
    "KernelMap",
    "ResBlock",
    "ResUNet",
    "ResUNetConfig",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseConvTranspose3d",
    "SparseLinear",
    "SparseReLU",
    "SparseTensor",
    "bf16_supported",
    "build_network",
    "cat",
    "count_parameters",
    "features_for_points",
    "get_default_algorithm",
    "kernel_offsets",
    "load_weights",
    "save_weights",
    "set_default_algorithm",
    "sparse_conv",
    "voxelize",
]
