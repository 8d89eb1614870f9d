"""Voxelisation, per-point inference and weight files for the coloring networks."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import InputError
from .resunet import NETWORKS, ResUNet, build_network
from .voxels import voxelize
from .weights_file import WEIGHTS_FORMAT

__all__ = [
    "voxelize",
    "features_for_points",
    "bf16_supported",
    "save_weights",
    "load_weights",
    "WEIGHTS_FORMAT",
]

_WEIGHTS_VERSION = 1

# features_for_points(bf16=None): bf16 autocast where the hardware runs bf16 natively and
# the architecture gains from it (ResUNetConfig.bf16_auto); the deviation from fp32
# (cosine >= 0.9993 per voxel, docs/sparse_conv.md) is far below the feature-space gaps
# that matter for matching.  UMEREG_NN_BF16=0/1 overrides the automatic choice.
_ENV_BF16 = "UMEREG_NN_BF16"


def bf16_supported(device: str | torch.device = "cpu") -> bool:
    """Whether bf16 GEMMs run natively (AVX512-BF16 / AMX on CPU; bf16 on CUDA)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if dev.type == "cpu":
        from umereg.hardware import torch_cpu_bf16

        return torch_cpu_bf16(torch)
    return False


def _resolve_bf16(bf16: bool | None, device: torch.device, model: nn.Module | None = None) -> bool:
    if bf16 is not None:
        return bool(bf16)
    env = os.environ.get(_ENV_BF16)
    if env is not None and env.strip() != "":
        return env.strip().lower() not in ("0", "false", "no", "off")
    cfg = getattr(model, "config", None)
    if cfg is not None and not getattr(cfg, "bf16_auto", True):
        return False
    return bf16_supported(device)


def features_for_points(
    model: nn.Module,
    points: np.ndarray,
    voxel_size: float,
    device: str | torch.device = "cpu",
    bf16: bool | None = None,
) -> np.ndarray:
    """Per-point features (N, out_dim) float32: voxelise, run ``model`` on the occupied
    voxels (eval mode, no grad, bf16 autocast if ``bf16`` -- ``None``: automatic), and give
    every point the feature of its voxel.  ``bf16=None``: on where bf16 is native and the
    architecture gains from it (``UMEREG_NN_BF16=0/1`` overrides)."""
    coords, p2v = voxelize(points, voxel_size)
    out_dim = int(getattr(model, "out_dim", 0)) or None
    if coords.shape[0] == 0:
        return np.zeros((0, out_dim or 0), np.float32)
    dev = torch.device(device)
    model = model.to(dev)
    was_training = model.training
    model.eval()
    use_bf16 = _resolve_bf16(bf16, dev, model)
    try:
        with torch.no_grad():
            c = torch.from_numpy(coords.astype(np.int64)).to(dev)
            ctx = (
                torch.autocast(dev.type, dtype=torch.bfloat16)
                if use_bf16
                else contextlib.nullcontext()
            )
            with ctx:
                try:
                    f = model(c)
                except ValueError as e:  # e.g. extent too large for the coordinate keys
                    raise InputError(str(e)) from e
            f = f.float().cpu().numpy()
    finally:
        model.train(was_training)
    return np.ascontiguousarray(f[p2v], dtype=np.float32)


def save_weights(
    model: ResUNet,
    path: str | os.PathLike,
    *,
    fp16: bool = True,
    meta: dict[str, Any] | None = None,
) -> None:
    """Save ``model``'s weights (floating tensors as fp16 when ``fp16``) with ``meta``.

    The architecture name and output size are stored in the meta (``arch``, ``out_dim``)
    so that :func:`load_weights` can rebuild the model.  ``meta`` must hold plain Python
    values (str, int, float, bool, None, lists, dicts)."""
    arch = getattr(model, "arch_name", None)
    if arch not in NETWORKS:
        raise InputError(f"model architecture {arch!r} is not a registered network name")
    sd = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        if fp16 and v.is_floating_point():
            v = v.to(torch.float16)
        sd[k] = v.contiguous().clone()
    m = dict(meta or {})
    m["arch"] = arch
    m["out_dim"] = int(model.out_dim)
    payload = {
        "format": WEIGHTS_FORMAT,
        "version": _WEIGHTS_VERSION,
        "meta": m,
        "state_dict": sd,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_weights(
    path: str | os.PathLike, device: str | torch.device = "cpu"
) -> tuple[ResUNet, dict[str, Any]]:
    """Load a file written by :func:`save_weights`: returns ``(model in eval mode, meta)``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"weights file {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - corrupt / foreign file
        raise InputError(f"cannot read weights file {path}: {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        raise InputError(f"{path} is not a umereg network weights file")
    meta = dict(payload.get("meta") or {})
    arch = meta.get("arch")
    if arch not in NETWORKS:
        raise InputError(f"{path}: unknown network architecture {arch!r}")
    model = build_network(arch, out_dim=int(meta.get("out_dim", 32)))
    sd = model.state_dict()
    loaded = payload["state_dict"]
    missing = set(sd) - set(loaded)
    extra = set(loaded) - set(sd)
    if missing or extra:
        raise InputError(
            f"{path}: weights do not match architecture {arch!r} "
            f"(missing {sorted(missing)[:3]}, unexpected {sorted(extra)[:3]})"
        )
    for k, v in loaded.items():
        if sd[k].shape != v.shape:
            raise InputError(f"{path}: tensor {k} has shape {tuple(v.shape)}, expected {tuple(sd[k].shape)}")
        sd[k] = v.to(sd[k].dtype)
    model.load_state_dict(sd)
    model.to(device).eval()
    return model, meta
