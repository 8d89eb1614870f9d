"""Tests of the LiDAR world simulator ``umereg.sim`` (small frame counts, < 60 s with a
warm numba cache; the very first run also compiles the kernels)."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from umereg import sim
from umereg.errors import InputError
from umereg.sim.world import DISTRICTS, D_DOWNTOWN, D_RESIDENTIAL, cached_world

WORLD = 3


@pytest.fixture(scope="module")
def world():
    return cached_world(WORLD)


@pytest.fixture(scope="module")
def built_up_poses(world):
    """Trajectory poses of world 3 that lie in built-up (downtown / residential) districts."""
    P = sim.generate_trajectory(world, 150, 0)
    d = world.district_at(P[:, :2, 3])
    P = P[np.isin(d, [D_DOWNTOWN, D_RESIDENTIAL])]
    assert len(P) > 10, "world 3 should have built-up stretches on its first trajectory"
    return P


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("kitti")
    seq = sim.simulate_sequence(out, frames=3, sensor="hdl64", world_seed=WORLD, seed=0, sequence="04",
                                progress=False)
    return out, seq


def _load_kitti(out, seq_name):
    """Read poses/calib exactly like a KITTI odometry loader (independent of umereg.sim)."""
    calib = {}
    for line in (out / "sequences" / seq_name / "calib.txt").read_text().splitlines():
        key, vals = line.split(":", 1)
        calib[key] = np.array([float(v) for v in vals.split()])
    Tr = np.vstack([calib["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    poses = []
    for line in (out / "poses" / f"{seq_name}.txt").read_text().splitlines():
        P = np.vstack([np.array([float(v) for v in line.split()]).reshape(3, 4), [0, 0, 0, 1]])
        poses.append(np.linalg.inv(Tr) @ P @ Tr)
    return calib, np.array(poses)


# ---------------------------------------------------------------------------------- sensors


def test_sensor_tables():
    assert set(sim.SENSORS) == {"hdl64", "hdl32", "vlp16"}
    h64, h32, v16 = sim.SENSORS["hdl64"], sim.SENSORS["hdl32"], sim.SENSORS["vlp16"]
    assert len(h64.elevations_deg) == 64 and len(h32.elevations_deg) == 32 and len(v16.elevations_deg) == 16
    assert h64.elevations_deg[0] == pytest.approx(2.0) and h64.elevations_deg[-1] == pytest.approx(-24.8)
    assert h32.elevations_deg[0] == pytest.approx(10.67) and h32.elevations_deg[-1] == pytest.approx(-30.67)
    assert np.allclose(np.diff(v16.elevations_deg), -2.0)
    assert h64.azimuth_steps == 2083 and h32.azimuth_steps == 1084 and v16.azimuth_steps == 1800
    assert h64.max_range == 120.0 and h64.mount_height == pytest.approx(1.73)
    assert 70 <= h32.max_range <= 100 and h32.mount_height == pytest.approx(1.84)
    assert v16.max_range == 100.0
    for s in sim.SENSORS.values():
        assert np.all(np.diff(s.elevations_deg) < 0)  # ring 0 = top beam
    with pytest.raises(InputError):
        sim.get_sensor("hdl128")


@pytest.mark.parametrize("name,lo,hi", [("hdl64", 100_000, 130_000), ("hdl32", 25_000, 40_000),
                                        ("vlp16", 15_000, 30_000)])
def test_point_counts_and_beam_elevations(world, built_up_poses, name, lo, hi):
    spec = sim.SENSORS[name]
    T = built_up_poses[len(built_up_poses) // 2].copy()
    T[:3, 3] += T[:3, 2] * (spec.mount_height - 1.73)  # same place, this sensor's mount height
    pts = sim.scan(world, T, name, np.random.default_rng(1))
    assert pts.dtype == np.float32 and pts.shape[1] == 4
    assert lo <= len(pts) <= hi, f"{name}: {len(pts)} points"
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1)) and pts[:, 3].std() > 0.02
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert r.max() <= spec.max_range + 0.1 and r.min() >= spec.min_range - 0.1
    # elevations of the returns cluster at the beam table
    el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    dist = np.abs(el[:, None] - spec.elevations_deg[None, :])
    assert np.percentile(dist.min(axis=1), 99.9) < 0.01
    hit_beams = np.unique(dist.argmin(axis=1))
    assert len(hit_beams) >= 0.9 * spec.n_beams
    # ring column (nuScenes .pcd.bin style) matches the nearest table entry
    ring_pts = sim.scan(world, T, name, np.random.default_rng(1), ring=True)
    assert ring_pts.shape == (len(pts), 5)
    assert np.array_equal(ring_pts[:, :4], pts)
    assert np.array_equal(ring_pts[:, 4].astype(int), dist.argmin(axis=1))


def test_scan_noise_and_labels(world, built_up_poses):
    T = built_up_poses[0]
    pts, lab = sim.scan(world, T, "hdl64", np.random.default_rng(5), labels=True)
    assert lab.shape == (len(pts),) and lab.dtype == np.uint8
    names = {sim.CLASS_NAMES[k] for k in np.unique(lab)}
    assert {"road", "building", "vegetation", "car", "sidewalk"} <= names
    # ground returns lie on the ground up to the range noise
    xw = pts[:, :3].astype(float) @ T[:3, :3].T + T[:3, 3]
    g = np.isin(lab, [sim.CLASS_NAMES.index(c) for c in ("road", "lane-marking", "sidewalk", "terrain")])
    res = xw[g, 2] - world.ground_height(xw[g, :2])
    assert abs(np.median(res)) < 0.005 and np.percentile(np.abs(res), 90) < 0.03
    # another rng: same geometry, different noise
    pts2 = sim.scan(world, T, "hdl64", np.random.default_rng(6))
    assert abs(len(pts2) - len(pts)) < 0.03 * len(pts) and not np.array_equal(pts[:1000], pts2[:1000])


def test_scan_rejects_bad_input(world):
    with pytest.raises(InputError):
        sim.scan(world, np.eye(3), "hdl64", np.random.default_rng(0))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(InputError):
        sim.scan(world, bad, "hdl64", np.random.default_rng(0))
    with pytest.raises(InputError):
        sim.scan(world, np.eye(4), "lidar9000", np.random.default_rng(0))
    with pytest.raises(InputError):
        sim.scan(world, np.eye(4), "hdl64", 0)


# ---------------------------------------------------------------------------------- worlds


def test_worlds_are_deterministic_and_differ(world):
    again = sim.generate_world(WORLD)
    assert np.array_equal(again.code, world.code) and np.array_equal(again.raise_mm, world.raise_mm)
    for k in world.prims:
        assert np.array_equal(again.prims[k], world.prims[k]), k
    other = sim.generate_world(8)
    assert other.style != world.style
    assert other.n_prims != world.n_prims or len(other.edges) != len(world.edges)
    for w in (world, other):
        c = w.counts
        assert c["buildings"] > 20 and c["trees"] > 50 and c["cars"] > 20 and c["poles"] > 20
        assert len(w.edges) >= 10
        hw = 2 * w.edge_hw
        assert hw.min() >= 7.5 and hw.max() <= 12.5  # roads 8-12 m wide
    with pytest.raises(InputError):
        sim.generate_world(-1)


# ---------------------------------------------------------------------------------- trajectories


def test_trajectory_steps_and_tilt(world):
    P = sim.generate_trajectory(world, 200, 3)
    assert P.shape == (200, 4, 4)
    R = P[:, :3, :3]
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-9)
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    assert 0.8 <= np.median(steps) <= 1.5 and steps.max() <= 1.55 and steps.min() > 0.2
    pitch = np.degrees(np.arcsin(np.clip(-P[:, 2, 0], -1, 1)))
    roll = np.degrees(np.arctan2(P[:, 2, 1], P[:, 2, 2]))
    assert np.abs(pitch).max() < 6 and np.abs(roll).max() < 6 and np.abs(pitch).max() > 0.05
    # the sensor rides at its mount height above the road, on the carriageway
    h = P[:, 2, 3] - world.ground_height(P[:, :2, 3])
    assert np.all(np.abs(h - 1.73) < 0.1)
    road = [sim.CLASS_NAMES.index(c) for c in ("road", "lane-marking")]
    assert np.isin(world.ground_cls[world.ground_code(P[:, :2, 3])], road).all()
    assert np.array_equal(P, sim.generate_trajectory(world, 200, 3))
    assert np.array_equal(P[:50], sim.generate_trajectory(world, 50, 3))  # shorter = prefix


def test_trajectory_keeps_clear_of_objects(world):
    """The car never drives through parked cars, walls or crowns: almost no ray ends within
    1.2 m of the sensor along a whole drive."""
    spec = sim.SENSORS["vlp16"]
    P = sim.generate_trajectory(world, 400, 2)
    for T in P[::10]:
        d = spec.beam_directions(0.0) @ T[:3, :3].T
        t, _, _, _ = world.cast(np.broadcast_to(T[:3, 3], d.shape), d, 100.0, 0)
        assert (t < 1.2).mean() < 0.01


def test_trajectory_revisits_places_from_other_directions(world):
    P = sim.generate_trajectory(world, 300, 1)
    xy = P[:, :2, 3]
    yaw = np.arctan2(P[:, 1, 0], P[:, 0, 0])
    pairs = np.array(sorted(cKDTree(xy).query_pairs(20.0)))
    dyaw = np.degrees(np.abs((yaw[pairs[:, 0]] - yaw[pairs[:, 1]] + np.pi) % (2 * np.pi) - np.pi))
    big = pairs[dyaw > 90]
    assert len(big) > 0
    # not only the two ends of one turn: the place is revisited later in the drive
    assert (np.abs(big[:, 0] - big[:, 1]) > 30).any()


# ---------------------------------------------------------------------------------- sequences


def test_kitti_layout(sequence):
    out, seq = sequence
    assert seq == out / "sequences" / "04"
    bins = sorted((seq / "velodyne").glob("*.bin"))
    assert [b.name for b in bins] == ["000000.bin", "000001.bin", "000002.bin"]
    for b in bins:
        a = np.fromfile(b, dtype=np.float32)
        assert a.size % 4 == 0 and 60_000 <= a.size // 4 <= 133_312  # any district; <= rays per sweep
    calib, poses = _load_kitti(out, "04")
    assert set(calib) == {"P0", "P1", "P2", "P3", "Tr"}
    assert all(v.size == 12 for v in calib.values())
    Tr = calib["Tr"].reshape(3, 4)
    assert np.allclose(np.round(Tr[:, :3]), [[0, -1, 0], [0, 0, -1], [1, 0, 0]])
    assert poses.shape == (3, 4, 4)
    assert len((seq / "times.txt").read_text().split()) == 3
    meta = json.loads((seq / "sim.json").read_text())
    assert meta["world_seed"] == WORLD and meta["seed"] == 0 and meta["sensor"] == "hdl64"
    assert meta["generator_version"] == sim.GENERATOR_VERSION and meta["frames"] == 3
    # inv(Tr) P_i Tr is the exact simulated sensor pose
    T = sim.generate_trajectory(cached_world(WORLD), 3, 0, mount_height=1.73)
    assert np.abs(poses - T).max() < 1e-9
    assert np.abs(sim.read_kitti_poses(out / "poses" / "04.txt", seq / "calib.txt") - T).max() < 1e-9


def test_poses_consistent_with_scans(sequence):
    out, seq = sequence
    _, T = _load_kitti(out, "04")
    scans = [np.fromfile(seq / "velodyne" / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4) for i in range(3)]
    for i, j in ((0, 1), (0, 2)):
        T_j_i = np.linalg.inv(T[j]) @ T[i]
        src = scans[i][:, :3].astype(np.float64)
        tree = cKDTree(scans[j][:, :3])
        near = (np.linalg.norm(src, axis=1) < 40) & (src[:, 2] > -1.2)  # off the ground, overlapping part
        med = {}
        for name, M in (("gt", T_j_i), ("identity", np.eye(4))):
            x = src[near] @ M[:3, :3].T + M[:3, 3]
            d, _ = tree.query(x)
            med[name] = float(np.median(d[d < 1.0]))
        assert med["gt"] < 0.05, med
        assert med["identity"] > 3 * med["gt"], med


def test_sequence_is_deterministic(tmp_path):
    a = sim.simulate_sequence(tmp_path / "a", frames=2, sensor="vlp16", world_seed=WORLD, seed=7, progress=False)
    b = sim.simulate_sequence(tmp_path / "b", frames=2, sensor="vlp16", world_seed=WORLD, seed=7, progress=False)
    c = sim.simulate_sequence(tmp_path / "c", frames=2, sensor="vlp16", world_seed=WORLD, seed=8, progress=False)

    def digest(root, _seq):
        files = sorted(p for p in root.rglob("*") if p.is_file())
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}

    da, db, dc = digest(tmp_path / "a", a), digest(tmp_path / "b", b), digest(tmp_path / "c", c)
    assert da == db and len(da) == 6
    assert da["sequences/00/velodyne/000000.bin"] != dc["sequences/00/velodyne/000000.bin"]
    # a shorter re-run into the same folder leaves no stale scans behind
    sim.simulate_sequence(tmp_path / "a", frames=1, sensor="vlp16", world_seed=WORLD, seed=7, progress=False)
    assert [p.name for p in sorted((a / "velodyne").iterdir())] == ["000000.bin"]
    assert len((tmp_path / "a" / "poses" / "00.txt").read_text().splitlines()) == 1


@pytest.mark.parametrize("kwargs", [dict(frames=0), dict(frames=2, sensor="hdl16"), dict(frames=2, sequence="x1"),
                                    dict(frames=2, world_seed=-3), dict(frames=2, seed=-1)])
def test_simulate_sequence_rejects_bad_options(tmp_path, kwargs):
    with pytest.raises(InputError):
        sim.simulate_sequence(tmp_path, progress=False, **kwargs)


# ---------------------------------------------------------------------------------- pairs and CLI


@pytest.mark.parametrize("dist,yaw", [(10.0, 0.0), (6.0, 180.0), (12.0, 90.0)])
def test_simulate_pair(dist, yaw):
    src, tgt, T = sim.simulate_pair(WORLD, "hdl64", dist, yaw, 2)
    assert src.dtype == np.float32 and tgt.dtype == np.float32 and src.shape[1] == tgt.shape[1] == 4
    assert len(src) > 80_000 and len(tgt) > 80_000
    assert np.linalg.norm(T[:2, 3]) == pytest.approx(dist, abs=0.5)
    ang = abs(math.degrees(math.atan2(T[1, 0], T[0, 0])))
    assert abs(ang - yaw) < 8.0
    near = (np.linalg.norm(src[:, :3], axis=1) < 30) & (src[:, 2] > -1.2)
    tree = cKDTree(tgt[:, :3])
    E = np.eye(4)
    E[:3, 3] = [0.3, -0.3, 0.0]
    med = {}
    for name, M in (("gt", T), ("off", E @ T)):
        d, _ = tree.query(src[near, :3].astype(float) @ M[:3, :3].T + M[:3, 3])
        med[name] = float(np.median(d[d < 1.0]))
    assert med["gt"] < 0.1 and med["off"] > 1.5 * med["gt"], med
    with pytest.raises(InputError):
        sim.simulate_pair(WORLD, "hdl64", -1.0, 0.0, 0)


def test_cli_simulate(tmp_path):
    from typer.testing import CliRunner

    from umereg.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["simulate", str(tmp_path / "o"), "--frames", "1", "--sensor", "vlp16", "--seed", "1",
                            "--world", str(WORLD), "--sequence", "05", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "sequences/05" in r.output and "s per scan" in r.output
    assert (tmp_path / "o" / "sequences" / "05" / "velodyne" / "000000.bin").is_file()
    for bad in (["--frames", "0"], ["--frames", "1", "--sensor", "hdl128"], ["--frames", "1", "--sequence", "abc"],
                ["--frames", "1", "--world", "-2"]):
        r = runner.invoke(app, ["simulate", str(tmp_path / "p"), *bad])
        assert r.exit_code == 2, (bad, r.output)
        assert "error" in r.output


def test_district_names():
    assert DISTRICTS == ("downtown", "residential", "suburban", "industrial", "park")
