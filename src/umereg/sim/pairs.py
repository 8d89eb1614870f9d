"""Single registration pairs simulated in-process (for demos and quick experiments)."""

from __future__ import annotations

import math

import numpy as np

from umereg.errors import InputError
from umereg.sim.lidar import scan
from umereg.sim.sensors import get_sensor
from umereg.sim.trajectory import lane_offset, pose_on_ground
from umereg.sim.world import World, cached_world


def road_frame(world: World, xy: np.ndarray):
    """For points ``xy`` (n, 2): distance to the nearest road centreline, that road's
    direction (unit, (n, 2)), its half width, and whether the point lies in a junction."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    pa = world.nodes[world.edges[:, 0]]
    pb = world.nodes[world.edges[:, 1]]
    ab = pb - pa
    L = np.linalg.norm(ab, axis=1)
    u = ab / L[:, None]
    rel = xy[:, None, :] - pa[None]
    s = np.clip((rel * u[None]).sum(-1), 0, L[None])
    d = np.linalg.norm(rel - s[..., None] * u[None], axis=-1)
    k = np.argmin(d, axis=1)
    dn = np.linalg.norm(xy[:, None, :] - world.nodes[None], axis=-1)
    in_junction = ((dn < world.node_radius[None] - 1.0) & (world.node_radius[None] > 0)).any(1)
    return d[np.arange(len(xy)), k], u[k], world.edge_hw[k], in_junction


def _lane_pose(world: World, rng):
    e = int(rng.integers(len(world.edges)))
    a, b = world.edges[e]
    if rng.random() < 0.5:
        a, b = b, a
    pa, pb = world.nodes[a], world.nodes[b]
    L = float(np.linalg.norm(pb - pa))
    u = (pb - pa) / L
    ra, rb = max(world.node_radius[a], 3.0), max(world.node_radius[b], 3.0)
    if L - ra - rb < 4.0:
        return None
    if rng.random() < 0.25:  # just before the junction ahead
        s = L - rb - rng.uniform(0.0, 6.0)
    else:
        s = rng.uniform(ra, L - rb)
    lo = lane_offset(world.edge_hw[e])
    xy = pa + u * s + np.array([u[1], -u[0]]) * lo
    return xy, math.atan2(u[1], u[0])


def mount_tilt_T(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """``T_vehicle_sensor`` (4x4) of a sensor mounted with ``roll`` (about x) then ``pitch``
    (about y) in degrees, same optical centre: a tilted mount."""
    r, p = math.radians(float(roll_deg)), math.radians(float(pitch_deg))
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    T = np.eye(4)
    T[:3, :3] = Ry @ Rx
    return T


def limit_fov(points: np.ndarray, fov_deg: float, centre_deg: float = 0.0) -> np.ndarray:
    """The points of a sensor-frame scan within a horizontal field of view of ``fov_deg``
    centred on azimuth ``centre_deg`` (0 = forward, +x): a solid-state or forward-facing
    sensor. ``fov_deg >= 360`` keeps everything."""
    fov_deg = float(fov_deg)
    if not (math.isfinite(fov_deg) and fov_deg > 0):
        raise InputError(f"fov_deg must be a positive number, got {fov_deg}")
    if fov_deg >= 360.0:
        return points
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0])) - float(centre_deg)
    az = (az + 180.0) % 360.0 - 180.0
    return points[np.abs(az) <= fov_deg / 2.0]


def pair_poses(world: World, world_seed: int, mount_height: float, distance_m: float, yaw_deg: float, seed: int,
               source_tilt_deg: tuple[float, float] = (0.0, 0.0),
               target_tilt_deg: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The two sensor poses of :func:`simulate_pair` (``T_world_source``, ``T_world_target``,
    tilted mounts included) without ray casting: the same seeded search on the roads."""
    rng = np.random.default_rng([int(seed), int(world_seed), 0x9A12])
    dyaw = math.radians(yaw_deg)

    best = None  # (score, src_xy, src_yaw, tgt_xy, tgt_yaw)
    for _ in range(60):
        src = _lane_pose(world, rng)
        if src is None:
            continue
        sxy, syaw = src
        ang = rng.uniform(0, 2 * math.pi, 72)
        cand = sxy[None] + distance_m * np.stack([np.cos(ang), np.sin(ang)], 1)
        tyaw = syaw + dyaw + rng.normal(0.0, math.radians(1.5), len(cand))
        d, u, hw, junc = road_frame(world, cand)
        lo = np.array([lane_offset(h) for h in hw])
        on_road = d < lo + 0.3  # in a driving lane, clear of the parked cars
        road_yaw = np.arctan2(u[:, 1], u[:, 0])
        diff = np.abs((tyaw - road_yaw + math.pi / 2) % math.pi - math.pi / 2)  # heading vs road axis
        score = np.where(on_road, 0.0, 10.0 + d) + np.where(junc, 0.0, np.degrees(diff) / 10.0)
        k = int(np.argmin(score + rng.random(len(cand)) * 1e-3))
        if best is None or score[k] < best[0]:
            best = (float(score[k]), sxy, syaw, cand[k], float(tyaw[k]))
        if score[k] < 1.5:  # on the road, heading within 15 deg of the road (or in a junction)
            break
    _, sxy, syaw, txy, tyaw = best
    for name, tilt in (("source_tilt_deg", source_tilt_deg), ("target_tilt_deg", target_tilt_deg)):
        if len(tilt) != 2 or not all(math.isfinite(float(v)) and abs(float(v)) <= 45.0 for v in tilt):
            raise InputError(f"{name} must be (roll, pitch) in [-45, 45] degrees, got {tilt!r}")
    T_s = pose_on_ground(world, float(sxy[0]), float(sxy[1]), syaw, mount_height) @ mount_tilt_T(*source_tilt_deg)
    T_t = pose_on_ground(world, float(txy[0]), float(txy[1]), tyaw, mount_height) @ mount_tilt_T(*target_tilt_deg)
    return T_s, T_t


def simulate_pair(world_seed: int = 0, sensor: str = "hdl64", distance_m: float = 5.0, yaw_deg: float = 0.0,
                  seed: int = 0, source_tilt_deg: tuple[float, float] = (0.0, 0.0),
                  target_tilt_deg: tuple[float, float] = (0.0, 0.0)):
    """A realistic registration pair: two sensor poses on the roads of world ``world_seed``,
    ``distance_m`` apart (horizontally) with a relative heading of about ``yaw_deg`` (within
    a few degrees; 90 deg pairs are found at junctions, 180 deg ones on opposite lanes).

    Returns ``(source, target, T_target_source)``: two float32 ``(N, 4)`` scans
    (x y z intensity, each in its own sensor frame) and the 4 x 4 float64 transform that
    maps source points into the target frame. Deterministic in all arguments.

    ``source_tilt_deg`` / ``target_tilt_deg``: (roll, pitch) of a tilted sensor mount on
    that car; the sweep is ray-cast from the tilted sensor, so its beams cross the ground
    obliquely as a real tilted mount's do, and the scan is in the tilted sensor frame.
    """
    spec = get_sensor(sensor)
    try:
        distance_m = float(distance_m)
        yaw_deg = float(yaw_deg)
    except (TypeError, ValueError) as exc:
        raise InputError(f"distance_m and yaw_deg must be numbers: {exc}") from exc
    if not (math.isfinite(distance_m) and 0.0 <= distance_m <= 100.0):
        raise InputError(f"distance_m must be in [0, 100] m, got {distance_m}")
    if not math.isfinite(yaw_deg):
        raise InputError(f"yaw_deg must be finite, got {yaw_deg}")
    for name, v in (("world_seed", world_seed), ("seed", seed)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise InputError(f"{name} must be a non-negative integer, got {v!r}")
    world = cached_world(int(world_seed))
    T_s, T_t = pair_poses(world, int(world_seed), spec.mount_height, distance_m, yaw_deg, int(seed),
                          source_tilt_deg, target_tilt_deg)
    source = scan(world, T_s, spec, np.random.default_rng([int(seed), int(world_seed), 1]))
    target = scan(world, T_t, spec, np.random.default_rng([int(seed), int(world_seed), 2]))
    T_ts = np.linalg.inv(T_t) @ T_s
    return source, target, T_ts
