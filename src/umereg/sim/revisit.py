"""Revisiting drives with drifting odometry, for loop-closure experiments.

:func:`simulate_revisit_sequence` writes a normal simulated KITTI-layout sequence (see
:mod:`umereg.sim.writer`) on a route that comes back to places it has seen, plus::

    OUT/sequences/XX/odometry.txt   drifted odometry, 3 x 4 row-major T_world_velo per scan
    OUT/sequences/XX/revisit.json   route seed, revisit statistics, drift model and parameters

``odometry.txt`` holds *LiDAR (velodyne) poses* ``T_world_velo`` in the simulator world
frame, **not** KITTI camera-0 poses: use them as they are, without the calib conversion.
The first odometry pose equals the ground-truth first pose. The ground truth stays in
``OUT/poses/XX.txt`` (camera-0 poses, ``T_velo = inv(Tr) @ P @ Tr`` with ``calib.txt``).

Revisit criterion (:func:`revisit_stats`): a *revisit pair* is ``(i, j)`` with
``j - i >= min_gap_frames`` and ground-truth sensor positions at most ``radius_m`` apart
(:func:`umereg.loopclosure.true_loops`); a *revisit frame* is a later frame ``j`` of such a
pair. *Revisit sites* are revisit frames picked greedily in frame order, each more than
``2 * radius_m`` away from every site picked before, so two sites never share a candidate
place: they count the distinct places where a loop can be closed (a long stretch of road
driven again gives one site every ~2 radius, a block circled twice counts once per place).
A route *revisits* when it has at least ``min_sites`` (default 3) sites.

Drift model (:func:`drift_odometry`): odometry integrates the true frame-to-frame motions
``D_k = inv(T_k) @ T_k+1`` with, per step of length ``L`` metres, a translation scale
error ``1 + scale_bias``, white translation noise ``N(0, (sigma_t L)^2)`` per axis, a yaw
bias ``bias_yaw_deg_per_m * L`` plus yaw noise ``N(0, sigma_yaw_deg^2 L)`` (a random walk,
independent of the frame rate), and roll / pitch noise ``N(0, sigma_rp_deg^2 L)``. With
the defaults (:data:`DEFAULT_DRIFT`) the heading drifts by about 1.5-2 degrees per 100 m
and the KITTI-style translation error over 100-400 m segments is about 1-2.5 %, roughly a
wheel / visual odometry (a good LiDAR odometry is ~3x better): after ~180 m the end point
is typically 1-3.5 m off, after ~600 m 15-35 m, so at a 10 m candidate radius long loops
start to be missed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from umereg.errors import InputError

DEFAULT_DRIFT = {
    "sigma_t": 0.01,  # white translation noise, fraction of the step length, per axis
    "sigma_yaw_deg": 0.05,  # yaw random walk, degrees per sqrt(metre)
    "bias_yaw_deg_per_m": 0.015,  # systematic yaw drift: 1.5 degrees per 100 m
    "scale_bias": 0.01,  # odometry over-estimates distances by 1 %
    "sigma_rp_deg": 0.01,  # roll / pitch random walk, degrees per sqrt(metre)
}


def _rot(roll, pitch, yaw):
    cx, sx, cy, sy, cz, sz = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw),
                              np.sin(yaw))
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def drift_odometry(T_world_sensor, seed: int, sigma_t: float = DEFAULT_DRIFT["sigma_t"],
                   sigma_yaw_deg: float = DEFAULT_DRIFT["sigma_yaw_deg"],
                   bias_yaw_deg_per_m: float = DEFAULT_DRIFT["bias_yaw_deg_per_m"], *,
                   scale_bias: float = DEFAULT_DRIFT["scale_bias"],
                   sigma_rp_deg: float = DEFAULT_DRIFT["sigma_rp_deg"]) -> np.ndarray:
    """Drifting odometry poses (F, 4, 4) for ground-truth poses ``T_world_sensor`` (F, 4, 4).

    ``O_0 = T_0`` and ``O_k+1 = O_k @ D'_k``, where ``D'_k`` is the true relative motion
    ``D_k = inv(T_k) @ T_k+1`` (length ``L = |t(D_k)|``) with errors in the sensor frame:
    translation ``(1 + scale_bias) t(D_k) + N(0, (sigma_t L)^2 I)``, rotation
    ``R(D_k) @ Rz(yaw) @ Ry(pitch) @ Rx(roll)`` with ``yaw = bias_yaw_deg_per_m L +
    N(0, sigma_yaw_deg^2 L)`` and ``roll, pitch ~ N(0, sigma_rp_deg^2 L)`` (degrees). A
    positive yaw bias turns the odometry to the left. Errors scale with the distance
    driven, so a standing car does not drift and the result hardly depends on the step.
    Deterministic in ``seed``.
    """
    T = np.asarray(T_world_sensor, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < 1:
        raise InputError(f"T_world_sensor must be an (F, 4, 4) stack of poses, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError("T_world_sensor contains NaN or infinite values")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    for name, v in (("sigma_t", sigma_t), ("sigma_yaw_deg", sigma_yaw_deg), ("sigma_rp_deg", sigma_rp_deg)):
        if not (math.isfinite(float(v)) and float(v) >= 0):
            raise InputError(f"{name} must be finite and >= 0, got {v!r}")
    for name, v in (("bias_yaw_deg_per_m", bias_yaw_deg_per_m), ("scale_bias", scale_bias)):
        if not math.isfinite(float(v)):
            raise InputError(f"{name} must be finite, got {v!r}")
    n = len(T)
    D = np.linalg.inv(T[:-1]) @ T[1:]
    L = np.linalg.norm(D[:, :3, 3], axis=1)
    rng = np.random.default_rng([int(seed), 0x0D0E7])
    z = rng.normal(size=(max(n - 1, 0), 6))  # one draw per step: tx ty tz yaw pitch roll
    t_noise = z[:, :3] * (float(sigma_t) * L)[:, None]
    sq = np.sqrt(L)
    yaw = np.deg2rad(float(bias_yaw_deg_per_m) * L + float(sigma_yaw_deg) * sq * z[:, 3])
    pitch = np.deg2rad(float(sigma_rp_deg) * sq * z[:, 4])
    roll = np.deg2rad(float(sigma_rp_deg) * sq * z[:, 5])
    O = np.empty_like(T)
    O[0] = T[0]
    for k in range(n - 1):
        Dk = np.eye(4)
        Dk[:3, :3] = D[k, :3, :3] @ _rot(roll[k], pitch[k], yaw[k])
        Dk[:3, 3] = (1.0 + float(scale_bias)) * D[k, :3, 3] + t_noise[k]
        O[k + 1] = O[k] @ Dk
    return O


def drift_stats(T_odo, T_gt, segment_lengths=(100.0, 200.0, 300.0, 400.0)) -> dict:
    """End-point errors and KITTI-style drift (mean translation error in % and rotation
    error in degrees per 100 m over all segments of the given path lengths that fit)."""
    T_odo, T_gt = np.asarray(T_odo, float), np.asarray(T_gt, float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1))])
    E = np.linalg.inv(T_odo[-1]) @ T_odo[0] @ np.linalg.inv(T_gt[0]) @ T_gt[-1]
    out = {
        "path_length_m": round(float(s[-1]), 3),
        "end_position_error_m": round(float(np.linalg.norm(T_odo[-1, :3, 3] - T_gt[-1, :3, 3])), 4),
        "end_yaw_error_deg": round(float(np.degrees(abs(math.atan2(E[1, 0], E[0, 0])))), 4),
    }
    t_err, r_err = [], []
    for seg in segment_lengths:
        for i in range(0, len(s), 1):
            j = int(np.searchsorted(s, s[i] + seg))
            if j >= len(s):
                break
            rel_o = np.linalg.inv(T_odo[i]) @ T_odo[j]
            rel_g = np.linalg.inv(T_gt[i]) @ T_gt[j]
            e = np.linalg.inv(rel_o) @ rel_g
            t_err.append(np.linalg.norm(e[:3, 3]) / seg)
            c = np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1)
            r_err.append(np.degrees(np.arccos(c)) / seg)
    if t_err:
        out["segment_translation_error_pct"] = round(100 * float(np.mean(t_err)), 3)
        out["segment_rotation_error_deg_per_100m"] = round(100 * float(np.mean(r_err)), 3)
    return out


def revisit_stats(T_world_sensor, min_gap_frames: int, radius_m: float) -> dict:
    """Revisit pairs, frames and sites of a trajectory (see the module docstring)."""
    from umereg.loopclosure import true_loops

    T = np.asarray(T_world_sensor, dtype=np.float64)
    pairs = true_loops(T, radius_m, min_gap_frames)
    frames = sorted({j for _, j in pairs})
    p = T[:, :3, 3]
    sites: list[int] = []
    for j in frames:
        if all(np.linalg.norm(p[j] - p[s]) > 2.0 * float(radius_m) for s in sites):
            sites.append(j)
    return {"n_pairs": len(pairs), "n_revisit_frames": len(frames), "sites": sites, "n_sites": len(sites)}


def find_revisiting_route(world_seed: int, n_frames: int, step: float, min_gap_frames: int, radius_m: float,
                          seeds=range(0, 200), *, min_sites: int = 3, mount_height: float = 1.73) -> int:
    """The first trajectory seed in ``seeds`` whose route in world ``world_seed``
    (``generate_trajectory(world, n_frames, seed, step=step)``) has at least ``min_sites``
    revisit sites (module docstring). Only trajectories are generated (no scans), so a
    search is cheap. Raises ``InputError`` when no seed qualifies.
    """
    from umereg.sim.trajectory import generate_trajectory
    from umereg.sim.world import cached_world

    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
        raise InputError(f"n_frames must be a positive integer, got {n_frames!r}")
    world = cached_world(int(world_seed))
    tried = 0
    for s in seeds:
        tried += 1
        T = generate_trajectory(world, int(n_frames), int(s), mount_height=mount_height, step=step)
        if revisit_stats(T, min_gap_frames, radius_m)["n_sites"] >= min_sites:
            return int(s)
    raise InputError(f"none of {tried} route seeds in world {world_seed} revisits {min_sites} places within "
                     f"{radius_m} m at least {min_gap_frames} frames later in {n_frames} frames of {step} m; "
                     "use more frames, a larger step or radius, or other seeds")


def _fmt_pose(T) -> str:
    return " ".join(f"{float(v):.12e}" for v in np.asarray(T)[:3].ravel())


def simulate_revisit_sequence(out_dir, *, frames: int = 120, step: float = 4.0, sensor: str = "hdl64",
                              world_seed: int = 0, seed: int | None = None, sequence: str = "00",
                              min_gap_frames: int = 30, radius_m: float = 10.0, progress: bool = True,
                              min_sites: int = 3, drift_seed: int | None = None,
                              drift: dict | None = None) -> Path:
    """Simulate a revisiting drive and its drifting odometry; returns the sequence folder.

    ``seed`` None picks the route with :func:`find_revisiting_route` (``min_gap_frames``,
    ``radius_m``, ``min_sites``); a given seed is used as is. Scans, ground truth, calib and
    ``sim.json`` come from :func:`umereg.sim.writer.simulate_sequence` (with ``step``); then
    ``odometry.txt`` (drifted ``T_world_velo``, 3 x 4 row-major, *not* camera poses: no
    calib conversion) and ``revisit.json`` are written in the sequence folder. ``drift``
    overrides :data:`DEFAULT_DRIFT` entries of :func:`drift_odometry`; ``drift_seed`` None
    derives the noise seed from (world_seed, route seed). Deterministic.
    """
    from umereg.sim.sensors import get_sensor
    from umereg.sim.writer import read_kitti_poses, simulate_sequence

    spec = get_sensor(sensor)
    params = dict(DEFAULT_DRIFT)
    if drift:
        unknown = set(drift) - set(params)
        if unknown:
            raise InputError(f"unknown drift parameters {sorted(unknown)}; known: {sorted(params)}")
        params.update({k: float(v) for k, v in drift.items()})
    if seed is None:
        route_seed = find_revisiting_route(world_seed, frames, step, min_gap_frames, radius_m,
                                           min_sites=min_sites, mount_height=spec.mount_height)
        source = "searched"
    else:
        route_seed, source = seed, "given"
    seq_dir = simulate_sequence(out_dir, frames=frames, sensor=sensor, world_seed=world_seed, seed=route_seed,
                                sequence=sequence, progress=progress, step=step)
    sequence = seq_dir.name
    T_gt = read_kitti_poses(Path(out_dir) / "poses" / f"{sequence}.txt", seq_dir / "calib.txt").reshape(-1, 4, 4)
    if drift_seed is None:
        drift_seed = int(np.random.SeedSequence([int(world_seed), int(route_seed), 0x0D0E7]).generate_state(1)[0])
    T_odo = drift_odometry(T_gt, int(drift_seed), **params)
    (seq_dir / "odometry.txt").write_text("".join(_fmt_pose(T) + "\n" for T in T_odo))
    meta = {
        "odometry": "odometry.txt: drifted odometry, one 3x4 row-major T_world_velo (LiDAR pose in the "
                    "simulator world frame) per scan; NOT camera-0 poses, use without calib conversion. "
                    "The first pose equals the ground truth's.",
        "ground_truth": f"poses/{sequence}.txt: camera-0 poses P_i; T_velo_i = inv(Tr) @ P_i @ Tr (calib.txt)",
        "world_seed": int(world_seed),
        "route_seed": int(route_seed),
        "route_seed_source": source,
        "sequence": sequence,
        "frames": int(frames),
        "step": float(step),
        "sensor": spec.name,
        "revisit": {"criterion": "sites: revisit frames j (some i <= j - min_gap_frames within radius_m), "
                                 "greedily in frame order, > 2 radius_m from earlier sites",
                    "radius_m": float(radius_m), "min_gap_frames": int(min_gap_frames), "min_sites": int(min_sites),
                    **revisit_stats(T_gt, min_gap_frames, radius_m)},
        "drift": {"model": "O_0 = T_0, O_k+1 = O_k @ D'_k; per step of L m: translation (1 + scale_bias) t + "
                           "N(0, (sigma_t L)^2) per axis, yaw bias_yaw_deg_per_m L + N(0, sigma_yaw_deg^2 L), "
                           "roll/pitch N(0, sigma_rp_deg^2 L) (degrees), in the sensor frame",
                  "seed": int(drift_seed), **params, **drift_stats(T_odo, T_gt)},
    }
    (seq_dir / "revisit.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return seq_dir
