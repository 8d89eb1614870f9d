"""The learned coloring: a sparse-conv U-Net over the rho-voxels of the SEM points."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umereg.errors import InputError


class LearnedColoring:
    """Per-point features from trained network weights (``umereg.nn``).

    The network sees the occupied voxels of the cloud (voxel size from the weights' meta,
    0.3 m outdoors) with a constant input feature; every point takes its voxel's L2-normalised
    32-d output. Voxels are aligned with the cloud's own frame (the pipeline passes
    ``origin``), so a UTM offset does not move the grid.
    """

    name = "learned"

    def __init__(self, model, meta: dict, device: str = "cpu"):
        self.model = model
        self.meta = meta
        self.device = device
        self.voxel_size = float(meta.get("voxel_size", 0.3))
        self.dim = int(meta.get("out_dim", 32))

    @classmethod
    def from_weights(cls, path, device: str = "cpu") -> "LearnedColoring":
        from umereg.nn import load_weights

        path = Path(path)
        if not path.is_file():
            raise InputError(f"weights file not found: {path}")
        model, meta = load_weights(path, device=device)
        return cls(model, meta, device)

    def __call__(self, points: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
        from umereg.nn import features_for_points

        p = np.asarray(points, dtype=np.float64)
        if origin is not None:
            o = np.asarray(origin, dtype=np.float64)
            p = p + (o - self.voxel_size * np.floor(o / self.voxel_size))
        return features_for_points(self.model, p, self.voxel_size, device=self.device)
