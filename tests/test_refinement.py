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
    with pytest.raises(Exception):
        RefinementConfig(coarse_voxel_factor=0.5)
