"""Simulated sequences in the KITTI odometry layout.

::

    OUT/sequences/XX/velodyne/NNNNNN.bin   float32 N x 4 (x y z intensity), sensor frame
    OUT/sequences/XX/calib.txt             P0..P3 (3 x 4) and Tr (velodyne -> camera 0)
    OUT/sequences/XX/times.txt             one timestamp (s) per scan
    OUT/sequences/XX/sim.json              world seed, sensor, generator version, sim seed
    OUT/poses/XX.txt                       3 x 4 row-major camera-0 poses, one per scan

As in KITTI, ``poses/XX.txt`` holds camera-0 poses ``P_i`` and the LiDAR pose is
``T_velo_i = inv(Tr) @ P_i @ Tr``. Here ``T_velo_i`` is exactly the simulated sensor pose
in the simulator's world frame (so, unlike KITTI, ``P_0`` is not the identity; relative
poses are unaffected). Ground truth between scans i (source) and j (target):
``T_j_i = inv(T_velo_j) @ T_velo_i`` maps points of scan i into the frame of scan j.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from umereg.errors import InputError
from umereg.sim.lidar import scan
from umereg.sim.sensors import get_sensor
from umereg.sim.trajectory import generate_trajectory
from umereg.sim.world import GENERATOR_VERSION, cached_world

# velodyne -> camera-0: the KITTI axis permutation (x_cam = -y_velo, y_cam = -z_velo,
# z_cam = x_velo) times a small fixed mounting rotation, plus a lever arm.
_R_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _small_rot(rx, ry, rz):
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


TR_VELO_TO_CAM = np.eye(4)
TR_VELO_TO_CAM[:3, :3] = _R_AXES @ _small_rot(np.deg2rad(0.41), np.deg2rad(-0.46), np.deg2rad(0.03))
TR_VELO_TO_CAM[:3, 3] = [-0.0040698, -0.0763162, -0.2717806]

# KITTI-like rectified projection matrices of the four cameras (fx = fy, principal point,
# baselines of the stereo pairs)
_K = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
_P_OFFSETS = ([0.0, 0.0, 0.0], [-386.1448, 0.0, 0.0], [45.38225, -0.1130887, 0.003779761],
              [-337.2877, 2.369057, 0.004915215])


def _fmt(values) -> str:
    return " ".join(f"{float(v):.12e}" for v in np.asarray(values).ravel())


def write_calib(path: Path) -> None:
    lines = []
    for k, off in enumerate(_P_OFFSETS):
        P = np.concatenate([_K, np.asarray(off)[:, None]], axis=1)
        lines.append(f"P{k}: {_fmt(P)}")
    lines.append(f"Tr: {_fmt(TR_VELO_TO_CAM[:3])}")
    path.write_text("\n".join(lines) + "\n")


def velo_to_cam_poses(T_world_velo: np.ndarray) -> np.ndarray:
    """Camera-0 poses ``P_i = Tr @ T_velo_i @ inv(Tr)`` (n, 4, 4)."""
    Tr = TR_VELO_TO_CAM
    return Tr[None] @ np.asarray(T_world_velo) @ np.linalg.inv(Tr)[None]


def read_kitti_calib(path) -> dict[str, np.ndarray]:
    """Parse a KITTI ``calib.txt`` into 3 x 4 arrays (``Tr`` returned as 4 x 4)."""
    out = {}
    for line in Path(path).read_text().splitlines():
        if ":" not in line:
            continue
        k, v = line.split(":", 1)
        a = np.array([float(x) for x in v.split()])
        out[k.strip()] = a.reshape(3, 4)
    if "Tr" in out:
        T = np.eye(4)
        T[:3] = out["Tr"]
        out["Tr"] = T
    return out


def read_kitti_poses(poses_txt, calib_txt) -> np.ndarray:
    """LiDAR poses ``T_velo_i = inv(Tr) @ P_i @ Tr`` (n, 4, 4) from a KITTI poses file."""
    Tr = read_kitti_calib(calib_txt)["Tr"]
    P = np.loadtxt(poses_txt, dtype=np.float64).reshape(-1, 3, 4)
    T = np.tile(np.eye(4), (len(P), 1, 1))
    T[:, :3] = P
    return np.linalg.inv(Tr)[None] @ T @ Tr[None]


_SEQ_RE = re.compile(r"^[0-9]{2,4}$")
_BIN_RE = re.compile(r"^[0-9]{6}\.bin$")


def simulate_sequence(out_dir, *, frames: int, sensor: str = "hdl64", world_seed: int = 0, seed: int = 0,
                      sequence: str = "00", progress: bool = True, step: float | None = None) -> Path:
    """Simulate ``frames`` scans driving through world ``world_seed`` and write them in the
    KITTI odometry layout under ``out_dir``. Returns ``out_dir/sequences/<sequence>``.

    ``step`` (metres between poses on straight road, see ``generate_trajectory``) is drawn
    per seed when None (KITTI-like ~1 m); when given it is also recorded in ``sim.json``.

    Deterministic: the same (world_seed, seed, sensor, frames, step) gives bit-identical files.
    Existing ``NNNNNN.bin`` files of the sequence beyond ``frames`` are removed so the
    folder always matches its poses file.
    """
    spec = get_sensor(sensor)
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise InputError(f"frames must be a positive integer, got {frames!r}")
    if frames > 100000:
        raise InputError(f"frames must be at most 100000, got {frames}")
    for name, v in (("world_seed", world_seed), ("seed", seed)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise InputError(f"{name} must be a non-negative integer, got {v!r}")
    if step is not None and (isinstance(step, bool) or not isinstance(step, (int, float, np.integer, np.floating))):
        raise InputError(f"step must be a number of metres or None, got {step!r}")
    sequence = str(sequence)
    if not _SEQ_RE.match(sequence):
        raise InputError(f"sequence must be 2-4 digits like '00', got {sequence!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output path {out_dir} exists and is not a directory")
    seq_dir = out_dir / "sequences" / sequence
    velo = seq_dir / "velodyne"
    try:
        velo.mkdir(parents=True, exist_ok=True)
        (out_dir / "poses").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create {velo}: {exc}") from exc

    world = cached_world(int(world_seed))
    T = generate_trajectory(world, int(frames), int(seed), mount_height=spec.mount_height, step=step)

    for f in velo.iterdir():  # stale scans of an earlier, longer run
        if _BIN_RE.match(f.name) and int(f.name[:6]) >= frames:
            f.unlink()

    n_points = []

    def run(advance=None):
        for i in range(frames):
            rng = np.random.default_rng([int(seed), int(world_seed), i, 0x5CA9])
            pts = scan(world, T[i], spec, rng)
            pts.astype("<f4").tofile(velo / f"{i:06d}.bin")
            n_points.append(len(pts))
            if advance is not None:
                advance()

    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
            TimeRemainingColumn

        with Progress(TextColumn("[bold]simulate[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TimeRemainingColumn(), transient=False) as bar:
            task = bar.add_task(f"seq {sequence} ({spec.name}, world {world_seed})", total=frames)
            run(lambda: bar.advance(task))
    else:
        run()

    P = velo_to_cam_poses(T)
    (out_dir / "poses" / f"{sequence}.txt").write_text("".join(_fmt(p[:3]) + "\n" for p in P))
    write_calib(seq_dir / "calib.txt")
    (seq_dir / "times.txt").write_text("".join(f"{i / spec.rate_hz:.6e}\n" for i in range(frames)))
    meta = {
        "generator": "umereg.sim",
        "generator_version": GENERATOR_VERSION,
        "world_seed": int(world_seed),
        "seed": int(seed),
        "sequence": sequence,
        "frames": int(frames),
        "sensor": spec.name,
        "sensor_spec": {
            "description": spec.description,
            "elevations_deg": [round(float(e), 6) for e in spec.elevations_deg],
            "azimuth_steps": int(spec.azimuth_steps),
            "max_range": float(spec.max_range),
            "min_range": float(spec.min_range),
            "mount_height": float(spec.mount_height),
            "range_sigma": float(spec.range_sigma),
            "rate_hz": float(spec.rate_hz),
        },
        "points_per_scan": {"min": int(min(n_points)), "max": int(max(n_points)),
                            "mean": round(float(np.mean(n_points)), 1)},
        "poses": "camera-0 poses P_i (KITTI); T_velo_i = inv(Tr) @ P_i @ Tr is the sensor pose in the "
                 "simulator world frame (P_0 is not the identity)",
        "ground_truth": "T_j_i = inv(T_velo_j) @ T_velo_i maps scan i (source) into scan j (target)",
        "world": world.summary(),
    }
    if step is not None:
        meta["step"] = float(step)
    (seq_dir / "sim.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return seq_dir
