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

    Two engines run the same network: ``numba`` (CPU inference without torch,
    :mod:`umereg.nn.forward_numba`) and ``torch`` (any torch device, bf16 autocast);
    ``auto`` takes numba on the CPU and torch elsewhere.
    """

    name = "learned"

    def __init__(self, model, meta: dict, device: str = "cpu", engine: str = "torch"):
        self.model = model
        self.meta = meta
        self.device = device
        self.engine = engine
        self.voxel_size = float(meta.get("voxel_size", 0.3))
        self.dim = int(meta.get("out_dim", 32))

    def mismatches(self, rho: float, descriptor_radius: float) -> list[str]:
        """Where a pipeline's settings differ from those the weights were trained with (their
        meta's ``voxel_size`` against the SEM voxel ``rho``, ``descriptor_radius`` against the
        UME radius): one line each, empty when they agree within 1 % or the meta is silent."""
        out = []
        for what, trained, used in (("SEM voxel (sem.voxel_size)", self.meta.get("voxel_size"), rho),
                                    ("descriptor radius (descriptor.radius)", self.meta.get("descriptor_radius"),
                                     descriptor_radius)):
            if trained is not None and abs(float(used) - float(trained)) > 0.01 * float(trained):
                out.append(f"{what} is {used:g} m, the weights were trained with {float(trained):g} m")
        return out

    @staticmethod
    def resolve_engine(engine: str, device: str) -> str:
        if engine not in ("auto", "numba", "torch"):
            raise InputError(f"unknown coloring engine {engine!r} (auto, numba or torch)")
        if engine == "auto":
            return "numba" if str(device) == "cpu" else "torch"
        if engine == "numba" and str(device) != "cpu":
            raise InputError(f"the numba engine runs on the CPU only (device {device!r}): use engine torch")
        return engine

    @classmethod
    def from_weights(cls, path, device: str = "cpu", engine: str = "auto") -> "LearnedColoring":
        path = Path(path)
        if not path.is_file():
            raise InputError(f"weights file not found: {path}")
        engine = cls.resolve_engine(engine, device)
        if engine == "numba":
            from umereg.nn.forward_numba import NumbaResUNet

            model, meta = NumbaResUNet.from_file(path)
        else:
            from umereg.errors import require_torch

            require_torch(f"the learned coloring's torch engine (device {device!r})")
            from umereg.nn.inference import load_weights

            model, meta = load_weights(path, device=device)
        return cls(model, meta, device, engine)

    def __call__(self, points: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        if origin is not None:
            o = np.asarray(origin, dtype=np.float64)
            p = p + (o - self.voxel_size * np.floor(o / self.voxel_size))
        if self.engine == "numba":
            from umereg.nn.forward_numba import features_for_points_numba

            return features_for_points_numba(self.model, p, self.voxel_size)
        from umereg.nn.inference import features_for_points

        return features_for_points(self.model, p, self.voxel_size, device=self.device)
