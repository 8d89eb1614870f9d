"""Sampling Equalizer Module (umereg.sem): beams, range-image surface, MLS, quality, API."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from umereg.config import SEMConfig
from umereg.errors import InputError
from umereg.geometry import voxel_downsample
from umereg.sem import equalize, resolve_method
from umereg.sem.beams import beams_from_elevation, beams_from_order, recover_beams
from umereg.sem.quality import constructed_scan, coverage, free_space_violations, spacing_cv

RHO = 0.3


@pytest.fixture(scope="module")
def scene():
    """Ground, a wall at x = 16 m and a box (x 10..12, |y| <= 2, up to z 0.2) in front of it:
    the 4 m gap between box and wall is shorter than the longest edge the mesher allows."""
    return constructed_scan(seed=0, wall_x=16.0)


@pytest.fixture(scope="module")
def sem_scene(scene):
    points, ring = scene
    return equalize(points, SEMConfig(method="range_image"))


def _kitti(shared_data, name="000000"):
    path = shared_data / "kitti" / "sequences" / "00" / "velodyne" / f"{name}.bin"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return np.fromfile(path, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


# --------------------------------------------------------------------------- beams


def test_beams_from_scan_order_match_the_constructed_beams(scene):
    points, ring = scene
    info = beams_from_order(points)
    assert info is not None and info.source == "order"
    assert info.n_beams == 64
    assert np.mean(info.beam == ring) > 0.99  # only seam points may fall into the neighbour row


def test_beams_recovered_without_ring_or_order(scene):
    points, ring = scene
    perm = np.random.default_rng(3).permutation(len(points))
    assert beams_from_order(points[perm]) is None  # shuffled: no scan order left
    info = recover_beams(points[perm])
    assert info is not None and info.source == "elevation"
    assert info.n_beams == 64
    assert np.mean(info.beam == ring[perm]) > 0.99


def test_beams_with_a_per_laser_vertical_offset(scene):
    # KITTI-like: lasers sit ~0.2 m off the frame origin, smearing elevations by ~1 deg at 10 m
    points, ring = scene
    shifted = points + np.array([0.0, 0.0, 0.21])
    perm = np.random.default_rng(4).permutation(len(points))
    info = beams_from_elevation(shifted[perm])
    assert info is not None and 64 <= info.n_beams <= 66
    # the box's points (a few sectors at another distance) may land a beam or two off
    assert np.mean(info.beam == ring[perm]) > 0.95


def test_random_cube_has_no_beams():
    cube = np.random.default_rng(1).uniform(-10, 10, (30_000, 3))
    assert recover_beams(cube) is None
    assert resolve_method(cube, SEMConfig())[0] == "mls"


# --------------------------------------------------------------------------- range image


def test_range_image_uniformity_and_coverage_on_constructed_scan(scene, sem_scene):
    points, _ = scene
    sem = sem_scene
    vox, _ = voxel_downsample(points, RHO, snap_to_centre=True)
    assert coverage(points, sem, RHO, max_range=50) >= 0.95
    cv = spacing_cv(sem, max_range=50)
    assert cv <= 0.35
    assert cv < spacing_cv(vox, max_range=50)
    # the ground between rings is filled: many more voxels than the raw grid
    assert len(sem) > 1.5 * len(vox)
    # every output point is a voxel centre
    frac = sem / RHO - 0.5
    assert np.allclose(frac, np.round(frac), atol=1e-6)


def test_no_surface_across_the_gap_behind_the_box(sem_scene):
    sem = sem_scene
    # the box hides the ground and the wall behind it: nothing may appear in the free
    # space between the box's back face (x = 12) and the wall (x = 25), above the ground
    gap = (sem[:, 0] > 12.0 + RHO) & (sem[:, 0] < 16.0 - RHO) & (np.abs(sem[:, 1]) < 1.5) & (sem[:, 2] > -1.73 + 1.5 * RHO)
    assert gap.sum() == 0
    # nor in front of the box above the ground (between sensor and box face)
    front = (sem[:, 0] > 3.0) & (sem[:, 0] < 10.0 - RHO) & (np.abs(sem[:, 1]) < 1.5) & (sem[:, 2] > -1.73 + 1.5 * RHO)
    assert front.sum() == 0


def test_disabling_the_discontinuity_test_bridges_the_gap(scene):
    # the gap test above is meaningful: with every edge accepted, the box-to-wall gap fills
    points, _ = scene
    loose = SEMConfig(method="range_image", steep_incidence_deg=0.001, min_incidence_deg=0.0)
    sem = equalize(points, loose)
    gap = (sem[:, 0] > 12.0 + RHO) & (sem[:, 0] < 16.0 - RHO) & (np.abs(sem[:, 1]) < 1.5) & (sem[:, 2] > -1.73 + 1.5 * RHO)
    assert gap.sum() > 20


def _added(sem, points):
    """SEM voxels that the raw voxel grid does not have (the surface the SEM made up)."""
    vox, _ = voxel_downsample(points, RHO, snap_to_centre=True)
    known = set(map(tuple, np.floor(vox / RHO).astype(np.int64)))
    keys = np.floor(sem / RHO).astype(np.int64)
    return sem[np.array([tuple(k) not in known for k in keys])]


def test_free_space_metric_sees_bridges(scene):
    points, _ = scene
    # a second viewpoint 3 m to the side looks into the gap behind the box
    origin = np.array([0.0, 3.0, 0.0])
    other, _ = constructed_scan(seed=1, wall_x=16.0, box=((10.0, -5.0, -1.73), (12.0, -1.0, 0.2)))
    other = other + origin
    good = _added(equalize(points, SEMConfig(method="range_image")), points)
    bad = _added(equalize(points, SEMConfig(method="range_image", steep_incidence_deg=0.001, min_incidence_deg=0.0)), points)
    # off the ground (voxel centres on a flat ground sit up to rho/2 above it, and grazing
    # rays pass through them legitimately)
    good = good[good[:, 2] > -1.73 + 1.5 * RHO]
    bad = bad[bad[:, 2] > -1.73 + 1.5 * RHO]
    n_good = free_space_violations(good, other, origin, radius=0.1, margin=1.0) * len(good)
    n_bad = free_space_violations(bad, other, origin, radius=0.1, margin=1.0) * len(bad)
    assert n_bad >= 10 and n_good <= n_bad / 3


def test_determinism(scene):
    points, ring = scene
    a = equalize(points, SEMConfig(method="range_image"), seed=0)
    b = equalize(points.copy(), SEMConfig(method="range_image"), seed=0)
    c = equalize(points, SEMConfig(method="range_image"), ring=ring, seed=0)
    assert np.array_equal(a, b)
    assert len(c) > 0.98 * len(a)


def test_ring_field_is_used(scene):
    points, ring = scene
    perm = np.random.default_rng(5).permutation(len(points))
    with_ring = equalize(points[perm], SEMConfig(method="range_image"), ring=ring[perm])
    in_order = equalize(points, SEMConfig(method="range_image"), ring=ring)
    assert np.array_equal(with_ring, in_order)  # point order does not matter once beams are known


def test_range_image_forced_on_unorganised_cloud_is_an_input_error():
    cube = np.random.default_rng(2).uniform(-5, 5, (20_000, 3))
    with pytest.raises(InputError, match="range_image"):
        equalize(cube, SEMConfig(method="range_image"))


# --------------------------------------------------------------------------- other methods, API


def test_voxel_and_none(scene):
    points, _ = scene
    vox = equalize(points, SEMConfig(method="voxel"))
    ref, _ = voxel_downsample(points, RHO, snap_to_centre=True)
    assert np.array_equal(vox, ref)
    none = equalize(points, SEMConfig(method="none"))
    assert none.dtype == np.float64 and np.array_equal(none, points)


def test_auto_picks_range_image_for_a_scan(scene):
    points, ring = scene
    assert resolve_method(points, SEMConfig())[0] == "range_image"
    assert resolve_method(points, SEMConfig(), ring)[0] == "range_image"


def test_mls_fills_small_holes_and_stays_on_the_surface():
    rng = np.random.default_rng(0)
    rho = 0.05
    # a wavy sheet sampled sparsely with holes
    xy = rng.uniform(0, 3, (6000, 2))
    keep = ~(((xy[:, 0] - 1.5) ** 2 + (xy[:, 1] - 1.5) ** 2) < 0.04 ** 2)
    xy = xy[keep]
    z = 0.1 * np.sin(2 * xy[:, 0])
    pts = np.c_[xy, z]
    sem = equalize(pts, SEMConfig(method="mls", voxel_size=rho))
    vox = equalize(pts, SEMConfig(method="voxel", voxel_size=rho))
    assert len(sem) >= len(vox)
    assert coverage(pts, sem, rho) == 1.0
    # every SEM point lies near the true surface
    assert np.max(np.abs(sem[:, 2] - 0.1 * np.sin(2 * sem[:, 0]))) < rho
    assert spacing_cv(sem) <= spacing_cv(vox) + 1e-9


def test_poisson_needs_open3d_or_works():
    pts = np.random.default_rng(0).normal(size=(3000, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    cfg = SEMConfig(method="poisson", voxel_size=0.1)
    try:
        import open3d  # noqa: F401
    except ImportError:
        with pytest.raises(InputError, match=r"umereg\[open3d\]"):
            equalize(pts, cfg)
        return
    sem = equalize(pts, cfg)
    assert coverage(pts, sem, 0.1) >= 0.99
    assert np.all(np.abs(np.linalg.norm(sem, axis=1) - 1.0) < 0.25)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((10, 2)), np.array([[0.0, np.nan, 1.0]] * 5)])
def test_bad_input_is_an_input_error(bad):
    with pytest.raises(InputError):
        equalize(bad, SEMConfig(method="voxel"))


def test_bad_ring_is_an_input_error(scene):
    points, ring = scene
    with pytest.raises(InputError, match="ring"):
        equalize(points, SEMConfig(method="range_image"), ring=ring[:-1])


def test_config_default_is_auto():
    assert SEMConfig().method == "auto"
    with pytest.raises(Exception):
        SEMConfig(method="bogus")


# --------------------------------------------------------------------------- real data


@pytest.mark.shared_data
def test_real_kitti_scan_quality(shared_data):
    p = _kitti(shared_data)
    info = recover_beams(p)
    assert info is not None and info.source == "order" and info.n_beams == 64
    sem = equalize(p, SEMConfig())
    vox, _ = voxel_downsample(p, RHO, snap_to_centre=True)
    assert coverage(p, sem, RHO, max_range=50) >= 0.95
    cv = spacing_cv(sem, max_range=50)
    assert cv <= 0.35
    assert cv < spacing_cv(vox, max_range=50)
    assert len(sem) > 1.3 * len(vox)


@pytest.mark.shared_data
def test_real_nuscenes_sweep_with_ring(shared_data):
    path = shared_data / "nuscenes" / "LIDAR_TOP_sample.pcd.bin"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    raw = np.fromfile(path, np.float32).reshape(-1, 5)
    p, ring = raw[:, :3].astype(np.float64), raw[:, 4]
    sem = equalize(p, SEMConfig(), ring=ring)
    assert coverage(p, sem, RHO, max_range=50) >= 0.95
    assert len(sem) > len(voxel_downsample(p, RHO)[0])


# --------------------------------------------------------------------------- CLI


def test_cli_sem(tmp_path, scene):
    from typer.testing import CliRunner

    from umereg.cli import app

    points, _ = scene
    src = tmp_path / "scan.npy"
    np.save(src, points)
    out = tmp_path / "sem.npy"
    runner = CliRunner()
    res = runner.invoke(app, ["sem", str(src), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    assert '"resolved_method": "range_image"' in res.output
    assert np.load(out).shape[1] == 3
    res = runner.invoke(app, ["sem", str(src), "--method", "bogus"])
    assert res.exit_code == 2
    cube = tmp_path / "cube.npy"
    np.save(cube, np.random.default_rng(0).uniform(-5, 5, (5000, 3)))
    res = runner.invoke(app, ["sem", str(cube), "--method", "range_image"])
    assert res.exit_code == 2


# --------------------------------------------------------------------------- maps: large unorganised clouds

MLS = SEMConfig(method="mls", voxel_size=RHO)
UTM_VOXELS = np.array([1_666_667, 13_333_333, 333])  # an offset of whole voxels, ~(0.5e6, 4e6, 100) m


@pytest.fixture(scope="module")
def map_cloud(scene):
    """Two overlapping copies of the constructed scan, 3.8 m apart, shuffled: a small map."""
    points, _ = scene
    m = np.concatenate([points, points[::2] + np.array([3.7, 0.9, 0.05])])
    return m[np.random.default_rng(5).permutation(len(m))]


def _keys(sem, shift=None):
    k = np.floor(sem / RHO).astype(np.int64)
    return set(map(tuple, k if shift is None else k - shift))


def test_mls_result_does_not_depend_on_point_order_or_uniform_duplicates(map_cloud):
    ref = equalize(map_cloud, MLS)
    assert len(ref) > len(voxel_downsample(map_cloud, RHO)[0])  # it fills something
    rng = np.random.default_rng(1)
    np.testing.assert_array_equal(equalize(map_cloud[rng.permutation(len(map_cloud))], MLS), ref)
    # every point twice / three times: the same sub-voxel centroids, bit for bit
    for k in (2, 3):
        dup = np.repeat(map_cloud, k, axis=0)
        np.testing.assert_array_equal(equalize(dup[rng.permutation(len(dup))], MLS), ref)
    # some points duplicated (overlapping scans): the centroids move a little, the voxels hardly
    part = np.concatenate([map_cloud, map_cloud[::3]])
    a, b = _keys(ref), _keys(equalize(part[rng.permutation(len(part))], MLS))
    assert len(a & b) / len(a | b) > 0.99


def test_mls_in_slabs_is_identical_to_one_pass(map_cloud):
    from umereg.sem.surface import mls_equalize

    ref = mls_equalize(map_cloud, MLS, tile_points=10**9)
    for tile in (60_000, 15_000):  # 3-4 slabs; at least 8 halos wide, so some hold more
        np.testing.assert_array_equal(mls_equalize(map_cloud, MLS, tile_points=tile), ref)


def test_mls_far_from_the_origin_matches_the_centred_cloud(map_cloud):
    ref = equalize(map_cloud, MLS)
    far_pts = map_cloud + UTM_VOXELS * RHO
    far = equalize(far_pts, MLS)
    a, b = _keys(ref), _keys(far, UTM_VOXELS)
    assert abs(len(far) - len(ref)) <= 2
    assert len(a & b) / len(a | b) > 0.999
    # auto: far from the origin is no sensor-frame scan, rejected without the beam search
    assert recover_beams(far_pts) is None
    np.testing.assert_array_equal(equalize(far_pts, SEMConfig()), far)


def test_large_shuffled_scan_still_gets_its_beams(scene):
    # more than beams.LARGE points: the elevation sample shows the beams, the full recovery runs
    from umereg.sem import beams

    points, ring = scene
    big = np.concatenate([points] * 3)
    perm = np.random.default_rng(2).permutation(len(big))
    assert len(big) > beams.LARGE
    info = recover_beams(big[perm])
    assert info is not None and info.source == "elevation" and info.n_beams == 64
    assert np.mean(info.beam == np.concatenate([ring] * 3)[perm]) > 0.99


def _synthetic_map(n: int, seed: int = 0) -> np.ndarray:
    """Ground (gentle waves) 120 m x 120 m, 40 wall / facade segments and 60 poles, at UTM
    offsets; n points, float64, in no order."""
    rng = np.random.default_rng(seed)
    n_g, n_w = int(n * 0.6), int(n * 0.3)
    n_p = n - n_g - n_w
    g = rng.uniform(-60, 60, (n_g, 2))
    ground = np.c_[g, 0.3 * np.sin(g[:, 0] / 7.0) * np.cos(g[:, 1] / 11.0)]
    seg = rng.integers(0, 40, n_w)
    a0 = rng.uniform(0, np.pi, 40)[seg]
    c = rng.uniform(-55, 55, (40, 2))[seg]
    s = rng.uniform(-8, 8, n_w)
    walls = np.c_[c[:, 0] + s * np.cos(a0), c[:, 1] + s * np.sin(a0), rng.uniform(0, 6, n_w)]
    pole = rng.integers(0, 60, n_p)
    ang = rng.uniform(0, 2 * np.pi, n_p)
    pc = rng.uniform(-55, 55, (60, 2))[pole]
    poles = np.c_[pc[:, 0] + 0.15 * np.cos(ang), pc[:, 1] + 0.15 * np.sin(ang), rng.uniform(0, 5, n_p)]
    m = np.concatenate([ground, walls, poles])
    m += rng.normal(scale=0.01, size=m.shape)
    m = m[rng.permutation(n)]
    m += np.array([500_000.0, 4_000_000.0, 100.0])
    return m


_MEMORY_CHILD = """
import json, os, sys, time
import numpy as np
from umereg.config import SEMConfig
from umereg.sem import equalize, resolve_method
p = np.load(sys.argv[1])
from umereg.sem.surface import mls_equalize
equalize(p[:20000].copy(), SEMConfig())  # kernels loaded / compiled, the slab path too
mls_equalize(p[:60000].copy(), SEMConfig(), tile_points=20000)
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
before = rss()
t0, c0 = time.perf_counter(), time.process_time()
out = equalize(p, SEMConfig())
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
# VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the (large) pytest parent
with open("/proc/self/status") as f:
    peak = next(int(l.split()[1]) for l in f if l.startswith("VmHWM:")) / 1024
print(json.dumps(dict(before=before, peak=peak, wall=wall, cpu=cpu, n_out=len(out),
                      method=resolve_method(p, SEMConfig())[0])))
"""


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="needs Linux /proc")
def test_two_million_point_map_in_bounded_memory(tmp_path):
    """The SEM of a 2 M-point map (48 MB of float64; sparse: ~0.85 sub-voxels per point, the
    costly case) in bounded memory: no N x k neighbour arrays, no N-sized sort keys, the MLS
    in slabs of ~1 M points (measured: ~180 MB on top of the input)."""
    n = 2_000_000
    path = tmp_path / "map.npy"
    np.save(path, _synthetic_map(n))
    proc = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(path)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rec = json.loads(proc.stdout.strip().splitlines()[-1])
    assert rec["method"] == "mls"
    extra = rec["peak"] - rec["before"]
    assert extra < 320, rec
    assert rec["n_out"] > 100_000
    assert rec["cpu"] < 20.0, rec  # ~1 s on one idle core
