"""The one-call API: ``umereg.register``."""

from __future__ import annotations

from typing import Any

from umereg.coloring.base import Coloring
from umereg.config import RegistrationConfig, preset as make_preset
from umereg.pipeline import Pipeline
from umereg.result import RegistrationResult


def register(
    source: Any,
    target: Any,
    preset: str = "outdoor",
    *,
    config: RegistrationConfig | None = None,
    coloring: Coloring | tuple[Coloring, Coloring] | None = None,
    progress=None,
    **overrides: Any,
) -> RegistrationResult:
    """Register ``source`` into ``target`` and return ``T_target_source`` with diagnostics.

    ``source`` / ``target``: (N, >=3) arrays, file paths (any format of ``umereg.io``) or
    Open3D point clouds. ``preset``: ``"outdoor"`` (LiDAR), ``"indoor"`` (depth fragments)
    or ``"object"``. ``overrides``: any config field, e.g. ``n_keypoints=5000``,
    ``seed=1``, ``weights="model.pt"`` or ``**{"selection.sigma": 1.0}``.
    ``config`` replaces the preset entirely; ``coloring`` replaces the configured one;
    ``progress`` is called with each stage's name as it starts.
    """
    cfg = config if config is not None else make_preset(preset)
    if overrides:
        cfg = cfg.with_overrides(**overrides)
    return Pipeline(cfg, coloring=coloring).register(source, target, progress=progress)
