"""Colorings: per-point transformation-invariant features (see ``base.Coloring``)."""

from umereg.coloring.base import Coloring
from umereg.coloring.geometric import GeometricColoring

__all__ = ["Coloring", "GeometricColoring"]
