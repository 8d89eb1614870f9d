"""The coloring interface: a per-point, transformation-invariant feature function.

A coloring maps the SEM points of one cloud, (N, 3) float64 metres in a local frame
whose origin (in the cloud's own frame) is ``origin``, to features (N, M) float32. The
pipeline centres every cloud before colouring it (precision with UTM-scale coordinates);
pose-invariant colorings ignore ``origin``. It must not depend on the cloud's pose (rigid motion) and should be robust
to how the surface was sampled. It sees one cloud at a time and never ground truth.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Coloring(Protocol):
    """Anything with ``dim``, ``name`` and ``__call__(points, origin=None) -> (N, dim) float32``."""

    dim: int
    name: str

    def __call__(self, points: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:  # pragma: no cover
        ...
