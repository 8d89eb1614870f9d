"""Oracle coloring for tests and ablations: a smooth function of *world* position.

Given each cloud's ground-truth pose ``T_world_cloud``, ``f(p) = phi(T_world_cloud p)``
where phi is a fixed random sum of sinusoids. It is exactly invariant to the cloud's rigid
motion, so only sampling differs between two clouds: it isolates the UME stages (and the
SEM) from the learned coloring. It needs ground truth, so it never runs at inference.
"""

from __future__ import annotations

import numpy as np

from umereg.geometry import transform_points


class OracleColoring:
    """``f_m(p) = 1 + 0.8 sin(w_m . x + b_m)`` with x = T_world_cloud p (all channels positive).

    Wavelengths are drawn in [wavelength_min, wavelength_max] metres, directions uniformly
    on the sphere, phases uniformly: pass the same seed for both clouds of a pair.
    """

    name = "oracle"

    def __init__(
        self,
        T_world_cloud: np.ndarray,
        *,
        dim: int = 32,
        seed: int = 0,
        wavelength_min: float = 4.0,
        wavelength_max: float = 12.0,
    ):
        rng = np.random.default_rng(seed)
        directions = rng.normal(size=(dim, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        wavelengths = rng.uniform(wavelength_min, wavelength_max, size=dim)
        self.frequencies = directions * (2 * np.pi / wavelengths)[:, None]
        self.phases = rng.uniform(0, 2 * np.pi, size=dim)
        self.T_world_cloud = np.asarray(T_world_cloud, dtype=np.float64)
        self.dim = dim

    def with_pose(self, T_world_cloud: np.ndarray) -> "OracleColoring":
        """The same world function seen from another cloud's pose."""
        other = object.__new__(OracleColoring)
        other.__dict__.update(self.__dict__)
        other.T_world_cloud = np.asarray(T_world_cloud, dtype=np.float64)
        return other

    def __call__(self, points: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        if origin is not None:
            p = p + np.asarray(origin, dtype=np.float64)
        x = transform_points(self.T_world_cloud, p)
        return (1.0 + 0.8 * np.sin(x @ self.frequencies.T + self.phases)).astype(np.float32)
