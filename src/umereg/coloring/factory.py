"""Choose the coloring a run uses from its config."""

from __future__ import annotations

import warnings

from umereg.coloring.base import Coloring
from umereg.coloring.geometric import GeometricColoring
from umereg.config import ColoringConfig
from umereg.errors import InputError


class GeometricFallbackWarning(UserWarning):
    """No learned weights are available: the training-free geometric coloring is used."""


def packaged_weights(preset: str):
    """Path of the shipped weights for ``preset``, or None when none ship."""
    from importlib import resources

    try:
        candidate = resources.files("umereg") / "weights" / f"{preset}.pt"
    except (ModuleNotFoundError, FileNotFoundError):  # pragma: no cover
        return None
    return candidate if candidate.is_file() else None


def make_coloring(config: ColoringConfig, preset: str = "outdoor", seed: int = 0) -> Coloring:
    """The coloring named by ``config.kind`` (``auto``: learned when weights exist, else geometric)."""
    if config.kind == "geometric":
        return GeometricColoring(config.geometric_scales, seed=seed)
    weights = config.weights or packaged_weights(preset)
    if weights is None:
        if config.kind == "learned":
            raise InputError(
                f"no learned weights for preset {preset!r}: pass --weights PATH or use the geometric coloring"
            )
        warnings.warn(
            f"no learned weights ship for preset {preset!r}: using the training-free geometric coloring "
            "(pass --weights PATH to use a trained network, or --coloring geometric to silence this)",
            GeometricFallbackWarning,
            stacklevel=3,
        )
        return GeometricColoring(config.geometric_scales, seed=seed)
    from umereg.coloring.learned import LearnedColoring

    return LearnedColoring.from_weights(weights, device=config.device, engine=config.engine)
