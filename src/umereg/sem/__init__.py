"""Sampling Equalizer Module (SEM), method.md section 1.1, on the CPU.

Turns a raw scan into a uniformly sampled surface: one point per ``rho``-voxel that the
reconstructed surface (or a raw point) touches, snapped to the voxel centre, so that local
UME integrals see the same sampling in both clouds of a pair.

``equalize(points, config, ring=None, seed=0)`` is the stage API. Methods
(``SEMConfig.method``):

* ``range_image`` — spinning-LiDAR scans in their sensor frame: beams recovered, adjacent
  beams stitched into triangles, triangles across depth discontinuities / at grazing
  angles rejected, the rest sampled (``umereg.sem.range_image``).
* ``mls`` — unorganised clouds: moving-least-squares projection of the empty voxels next
  to the data (``umereg.sem.surface``), numpy/numba only.
* ``poisson`` — unorganised clouds: screened Poisson through open3d-cpu (optional extra
  ``umereg[open3d]``), trimmed, sampled.
* ``auto`` — ``range_image`` when beams are found (ring given, scan order, elevations),
  else ``mls``.
* ``voxel`` — plain voxel grid, snapped (the paper's "no SEM" ablation); ``none`` — the
  points unchanged.

All methods are deterministic; ``seed`` is accepted for the stage API (the current
methods draw no random numbers).
"""

from __future__ import annotations

import numpy as np

from umereg.config import SEMConfig
from umereg.errors import InputError
from umereg.geometry import voxel_downsample
from umereg.sem.beams import BeamInfo, recover_beams

__all__ = ["equalize", "resolve_method", "recover_beams", "BeamInfo"]


def _check_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise InputError(f"SEM expects an (N, 3) array of points, got shape {p.shape}")
    p = np.ascontiguousarray(p[:, :3], dtype=np.float64)
    if len(p) == 0:
        raise InputError("SEM got an empty cloud")
    if not np.all(np.isfinite(p)):
        raise InputError("SEM got NaN or infinite coordinates; drop them first")
    return p


def resolve_method(points: np.ndarray, config: SEMConfig, ring: np.ndarray | None = None
                   ) -> tuple[str, BeamInfo | None]:
    """The concrete method ``auto`` stands for on this cloud, with the beams when found."""
    if config.method != "auto":
        return config.method, None
    info = recover_beams(points, ring)
    if info is not None:
        return "range_image", info
    return "mls", None


def equalize(points: np.ndarray, config: SEMConfig, *, ring: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    """SEM of one cloud: (N, 3) points -> (M, 3) float64 voxel-centre samples.

    ``points`` are in the sensor frame for LiDAR scans (the range image needs the sensor at
    the origin); ``ring`` (N,) optional beam id per point. Raises InputError for unusable
    input, including ``range_image`` forced on a cloud without beam structure.
    """
    p = _check_points(points)
    if ring is not None:
        ring = np.asarray(ring)
        if ring.shape != (len(p),):
            raise InputError(f"ring must hold one value per point: {ring.shape} for {len(p)} points")
    method, info = resolve_method(p, config, ring)
    rho = config.voxel_size
    if method == "none":
        return p.copy()
    if method == "voxel":
        return voxel_downsample(p, rho, snap_to_centre=True)[0]
    if method == "range_image":
        from umereg.sem.range_image import range_image_equalize

        return range_image_equalize(p, config, ring=ring, info=info)
    if method == "mls":
        from umereg.sem.surface import mls_equalize

        return mls_equalize(p, config)
    if method == "poisson":
        from umereg.sem.surface import poisson_equalize

        # a LiDAR scan in its sensor frame: orient normals towards the sensor
        origin = np.zeros(3) if (ring is not None or recover_beams(p) is not None) else None
        return poisson_equalize(p, config, sensor_origin=origin)
    raise InputError(f"unknown SEM method {method!r}")  # pragma: no cover - pydantic guards it
