"""Procedural LiDAR world simulator: worlds, spinning-LiDAR ray casting, trajectories,
and sequences written in the KITTI odometry layout.

Typical use::

    from umereg import sim
    seq_dir = sim.simulate_sequence("out", frames=100, sensor="hdl64", world_seed=3, seed=0)
    src, tgt, T_tgt_src = sim.simulate_pair(world_seed=3, sensor="hdl64", distance_m=10, yaw_deg=90, seed=1)

    world = sim.generate_world(3)
    poses = sim.generate_trajectory(world, 300, seed=0)         # (300, 4, 4) T_world_sensor
    pts = sim.scan(world, poses[0], "hdl64", np.random.default_rng(0))  # (N, 4) float32

Ground-truth convention: ``T_target_source`` maps source points into the target frame;
for frames i (source) and j (target) ``T_j_i = inv(T_velo_j) @ T_velo_i``.
See ``docs/simulator.md``.
"""

from umereg.sim._shapes import CLASS_NAMES
from umereg.sim.lidar import scan
from umereg.sim.pairs import limit_fov, mount_tilt_T, simulate_pair
from umereg.sim.sensors import SENSORS, SensorSpec, get_sensor
from umereg.sim.trajectory import generate_trajectory
from umereg.sim.world import GENERATOR_VERSION, World, generate_world
from umereg.sim.writer import (
    TR_VELO_TO_CAM,
    read_kitti_calib,
    read_kitti_poses,
    simulate_sequence,
)

__all__ = [
    "CLASS_NAMES",
    "GENERATOR_VERSION",
    "SENSORS",
    "SensorSpec",
    "TR_VELO_TO_CAM",
    "World",
    "generate_trajectory",
    "generate_world",
    "get_sensor",
    "limit_fov",
    "mount_tilt_T",
    "read_kitti_calib",
    "read_kitti_poses",
    "scan",
    "simulate_pair",
    "simulate_sequence",
]
