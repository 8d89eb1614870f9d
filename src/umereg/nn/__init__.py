"""Learned voxel coloring: the ResUNet networks, a pure-PyTorch sparse 3-D conv backend for
training (any torch device), and a torch-free numba forward pass for CPU inference.

See ``docs/sparse_conv.md`` for conventions, verification against dense convolutions and
timings. Names are imported on first use (module ``__getattr__``), so ``umereg.nn.voxels``,
``umereg.nn.weights_file`` and ``umereg.nn.forward_numba`` load without torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "bf16_supported": "inference",
    "features_for_points": "inference",
    "load_weights": "inference",
    "save_weights": "inference",
    "voxelize": "voxels",
    "read_weights": "weights_file",
    "NumbaResUNet": "forward_numba",
    "features_for_points_numba": "forward_numba",
    "ResBlock": "layers",
    "SparseBatchNorm": "layers",
    "SparseLinear": "layers",
    "SparseReLU": "layers",
    "NETWORKS": "architectures",
    "ResUNetConfig": "architectures",
    "ResUNet": "resunet",
    "build_network": "resunet",
    "count_parameters": "resunet",
    "CoordinateManager": "sparse",
    "KernelMap": "sparse",
    "SparseConv3d": "sparse",
    "SparseConvTranspose3d": "sparse",
    "SparseTensor": "sparse",
    "cat": "sparse",
    "get_default_algorithm": "sparse",
    "kernel_offsets": "sparse",
    "set_default_algorithm": "sparse",
    "sparse_conv": "sparse",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'umereg.nn' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
