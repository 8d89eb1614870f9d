"""One LiDAR sweep: ray casting plus the sensor model (noise, dropout, intensity)."""

from __future__ import annotations

import math
import zlib

import numpy as np

from umereg.errors import InputError
from umereg.sim._shapes import C_CAR_GLASS, C_VEG, C_WINDOW
from umereg.sim.sensors import SensorSpec, get_sensor


def _beam_gains(spec: SensorSpec) -> np.ndarray:
    """Fixed per-laser intensity gains of this sensor unit (like a factory calibration)."""
    rng = np.random.default_rng(zlib.crc32(spec.name.encode()))
    return np.clip(rng.normal(1.0, 0.08, spec.n_beams), 0.75, 1.25)


def _check_pose(T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"T_world_sensor must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise InputError("T_world_sensor must be a rigid transform (orthonormal rotation, det +1)")
    return T


def scan(world, T_world_sensor, sensor, rng: np.random.Generator, *, ring: bool = False,
         labels: bool = False):
    """Simulate one sweep of ``sensor`` at pose ``T_world_sensor`` (4x4, sensor -> world).

    Returns the points in the sensor frame (x forward, y left, z up) as float32 ``(N, 4)``
    ``x y z intensity`` (intensity in [0, 1]), or ``(N, 5)`` with the ring index (0 = top
    beam) as fifth column when ``ring=True`` (nuScenes ``.pcd.bin`` style). With
    ``labels=True`` a second array holds each point's semantic class id (uint8, see
    ``umereg.sim.CLASS_NAMES``). Points are in firing order (azimuth-major). The sweep is
    instantaneous (no motion distortion); all randomness comes from ``rng``.

    Sensor model: Gaussian range noise (``sensor.range_sigma``); returns lost at random
    with a probability that grows at grazing incidence, with range (earlier for dark
    surfaces, through a detection range scaled by sqrt(reflectivity)) and on glass;
    intensity = reflectivity x (0.3 + 0.7 cos(incidence)) x laser gain x a mild range
    falloff, with multiplicative and additive noise, clipped to [0, 1].
    """
    spec = get_sensor(sensor)
    T = _check_pose(T_world_sensor)
    if not isinstance(rng, np.random.Generator):
        raise InputError("rng must be a numpy.random.Generator (np.random.default_rng(seed))")
    step = 2.0 * math.pi / spec.azimuth_steps
    phase = float(rng.uniform(0.0, step))
    salt = int(rng.integers(0, 2**62))
    d_s = spec.beam_directions(phase)
    n = d_s.shape[0]
    R = T[:3, :3]
    d_w = d_s @ R.T
    origins = np.broadcast_to(T[:3, 3], (n, 3))
    t, nrm, refl, cls = world.cast(origins, d_w, spec.max_range + 0.5, salt)

    # all random draws have fixed sizes, so a scan depends only on the generator state
    u_drop = rng.random(n)
    noise_r = rng.normal(0.0, spec.range_sigma, n)
    noise_i = rng.normal(0.0, 1.0, (n, 2))

    hit = np.isfinite(t)
    tt = np.where(hit, t, 0.0)
    cos_inc = np.abs(np.einsum("ij,ij->i", nrm.astype(np.float64), d_w))
    cos_inc = np.clip(cos_inc, 0.0, 1.0)
    rho = refl.astype(np.float64)
    # grazing incidence
    p_graze = 0.7 * np.clip((0.09 - cos_inc) / 0.09, 0.0, 1.0) + 0.12 * (1.0 - cos_inc) ** 12
    # range: detection range shrinks for dark targets and at oblique incidence
    r_det = spec.detect_range * np.sqrt(np.clip(rho, 0.02, 1.0) / 0.35) * (0.6 + 0.4 * np.sqrt(cos_inc))
    p_range = 1.0 / (1.0 + np.exp(-(tt - r_det) / (0.08 * r_det + 1e-9)))
    p_mat = np.where((cls == C_WINDOW) | (cls == C_CAR_GLASS), 0.5, np.where(cls == C_VEG, 0.05, 0.0))
    p_keep = (1.0 - spec.base_dropout) * (1.0 - np.clip(p_graze, 0, 1)) * (1.0 - p_range) * (1.0 - p_mat)
    keep = hit & (tt >= spec.min_range) & (tt <= spec.max_range) & (u_drop < p_keep)

    r = tt + noise_r
    pts = d_s * r[:, None]
    beam = np.tile(np.arange(spec.n_beams), spec.azimuth_steps)
    gain = _beam_gains(spec)[beam]
    falloff = 1.0 / np.sqrt(1.0 + (tt / (0.7 * spec.max_range)) ** 2)
    inten = rho * (0.3 + 0.7 * cos_inc) * gain * falloff
    inten = inten * (1.0 + 0.08 * noise_i[:, 0]) + 0.01 * noise_i[:, 1]
    inten = np.clip(inten, 0.0, 1.0)

    cols = 5 if ring else 4
    out = np.empty((int(keep.sum()), cols), dtype=np.float32)
    out[:, :3] = pts[keep]
    out[:, 3] = inten[keep]
    if ring:
        out[:, 4] = beam[keep]
    if labels:
        return out, cls[keep].copy()
    return out
