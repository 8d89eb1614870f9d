"""Sampling Equalizer Module (umereg.sem): beams, range-image surface, MLS, quality, API."""

from __future__ import annotations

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
