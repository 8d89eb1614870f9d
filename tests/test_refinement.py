"""ICP refinement: the staged ICP recovers a known motion; the wide stages on a coarser source."""

import pickle

import numpy as np
import pytest

from umereg.config import RefinementConfig, preset
from umereg.geometry import make_T, rotation_z, transform_points
from umereg.metrics import registration_errors
from umereg.refinement import prepare_icp, refine_prepared
from scenes import sample_scene


@pytest.fixture(scope="module")
def clouds():
    rng = np.random.default_rng(3)
    target = sample_scene(rng, 40_000)
    source_world = sample_scene(rng, 40_000)  # another sampling of the same scene
    T_gt = make_T(rotation_z(np.deg2rad(20.0)), np.array([3.0, -1.5, 0.2]))  # T_target_source
    source = transform_points(np.linalg.inv(T_gt), source_world)
    return prepare_icp(source, 0.3, 2), prepare_icp(target, 0.3, 2), T_gt


@pytest.mark.parametrize("factor", [1.0, 2.0, 3.0])
def test_staged_icp_recovers_the_motion_from_a_rough_start(clouds, factor):
    src, tgt, T_gt = clouds
    T0 = make_T(rotation_z(np.deg2rad(3.0)), np.array([0.8, 0.5, 0.0])) @ T_gt  # 3 deg, ~1 m off
    T = refine_prepared(src, tgt, T0, RefinementConfig(coarse_voxel_factor=factor), n_threads=2)
    rre, rte = registration_errors(T, T_gt)
    assert rre < 0.15 and rte < 0.05, (rre, rte)


def test_the_coarser_source_is_made_once_and_not_pickled(clouds):
    src, _, _ = clouds
    c = src.coarser(0.6)
    assert src.coarser(0.6) is c and src.coarser(0.0) is src.cloud
    assert c.size() < 0.7 * src.cloud.size()
    back = pickle.loads(pickle.dumps(src))
    assert back._coarser == {} and back.coarser(0.6).size() == c.size()


def test_coarse_stages_on_a_coarser_source_are_opt_in():
    for name in ("outdoor", "indoor", "object"):
        assert preset(name).refinement.coarse_voxel_factor == 1.0
    # the reference's point-to-point ICP outdoors; GICP for fragments and objects
    assert [preset(n).refinement.method for n in ("outdoor", "indoor", "object")] == ["icp", "gicp", "gicp"]
    with pytest.raises(Exception):
        RefinementConfig(coarse_voxel_factor=0.5)


@pytest.mark.parametrize("factor", [1.0, 2.0])
def test_gicp_recovers_the_motion_from_a_rough_start(clouds, factor):
    src, tgt, T_gt = clouds
    T0 = make_T(rotation_z(np.deg2rad(3.0)), np.array([0.8, 0.5, 0.0])) @ T_gt
    cfg = RefinementConfig(method="gicp", coarse_voxel_factor=factor)
    T = refine_prepared(src, tgt, T0, cfg, n_threads=2)
    rre, rte = registration_errors(T, T_gt)
    assert rre < 0.15 and rte < 0.05, (rre, rte)


def test_gicp_covariances_are_estimated_once_per_cloud_and_not_pickled(clouds):
    src, _, _ = clouds
    c = src.with_covariances(0.0, 20)
    assert src.with_covariances(0.0, 20) is c and c is not src.cloud
    assert c.size() == src.cloud.size() and np.isfinite(c.covs()).all()
    assert src.with_covariances(0.0, 10) is not c  # another neighbourhood: another estimate
    assert src.with_covariances(0.6, 20).size() == src.coarser(0.6).size()
    back = pickle.loads(pickle.dumps(src))
    assert back._covariances == {} and back.with_covariances(0.0, 20).size() == c.size()
    with pytest.raises(Exception):
        RefinementConfig(method="gicp", covariance_neighbors=2)


def test_gicp_holds_a_corridor_along_which_point_to_point_icp_slides():
    """Two walls and a floor with one box on it, sampled twice with 3 mm noise: from a start
    6 cm off along the corridor, point-to-point ICP (the indoor stages) keeps most of the
    offset - the walls' nearest points pull across, not along - while GICP's plane-to-plane
    residuals let the box pull it home."""
    rng = np.random.default_rng(5)

    def corridor(n):
        x = rng.uniform(0, 6, n)
        side = rng.integers(0, 3, n)
        y = np.where(side == 0, 0.0, np.where(side == 1, 2.0, rng.uniform(0, 2, n)))
        z = np.where(side == 2, 0.0, rng.uniform(0, 2.5, n))
        box = rng.uniform([2.8, 0.8, 0.0], [3.2, 1.2, 0.4], (n // 20, 3))
        return np.r_[np.c_[x, y, z], box] + rng.normal(0, 0.003, (n + n // 20, 3))

    target = corridor(60_000)
    T_gt = make_T(rotation_z(np.deg2rad(10.0)), np.array([0.3, 0.1, 0.0]))
    source = transform_points(np.linalg.inv(T_gt), corridor(60_000))
    src, tgt = prepare_icp(source, 0.025, 2), prepare_icp(target, 0.025, 2)
    T0 = make_T(rotation_z(np.deg2rad(2.0)), np.array([0.06, -0.03, 0.01])) @ T_gt
    cfg = preset("indoor").refinement
    _, rte_icp = registration_errors(refine_prepared(src, tgt, T0, cfg.model_copy(update={"method": "icp"}), 2), T_gt)
    rre, rte = registration_errors(refine_prepared(src, tgt, T0, cfg.model_copy(update={"method": "gicp"}), 2), T_gt)
    assert rre < 0.1 and rte < 0.015, (rre, rte)
    assert rte_icp > 3 * rte, (rte_icp, rte)
