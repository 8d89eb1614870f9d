"""The coloring network architectures by name (torch-free: read by both forward engines)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ResUNetConfig", "NETWORKS"]


@dataclass(frozen=True)
class ResUNetConfig:
    enc_channels: tuple[int, ...]  # output channels of conv1..convL
    enc_strides: tuple[int, ...]  # stride of conv1..convL (conv1 is stride 1)
    dec_channels: tuple[int, ...]  # output channels of the transposed convs, deepest first
    head_channels: int
    in_channels: int = 1
    bn_momentum: float = 0.1
    # features_for_points(bf16=None) uses bf16 autocast for this net where bf16 is native:
    # measured 1.26x faster forward for resunet_small2, no gain for the half-width net
    # (memory-bound), deviation cos >= 0.9993 for both (docs/sparse_conv.md).
    bf16_auto: bool = True


NETWORKS: dict[str, ResUNetConfig] = {
    # Reference ResUNetSmall2 (~7.2 M weights).
    "resunet_small2": ResUNetConfig(
        enc_channels=(32, 64, 64, 128, 256),
        enc_strides=(1, 2, 2, 2, 3),
        dec_channels=(128, 128, 64, 64),
        head_channels=64,
    ),
    # Same topology, half the channels (~1.8 M weights, ~3-4x cheaper).
    "resunet_small2_half": ResUNetConfig(
        enc_channels=(16, 32, 32, 64, 128),
        enc_strides=(1, 2, 2, 2, 3),
        dec_channels=(64, 64, 32, 32),
        head_channels=32,
        bf16_auto=False,
    ),
}
