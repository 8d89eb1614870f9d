"""End-to-end pipeline: large rotations with the oracle coloring, precision, bad input."""

import warnings

import numpy as np
import pytest

import umereg
from umereg.coloring.oracle import OracleColoring
from umereg.errors import DegenerateInputError, InputError
from umereg.geometry import invert_T, make_T, rotation_z, transform_points, translation_T
from umereg.metrics import registration_errors
from scenes import sample_scene

FAST = {"n_keypoints": 2500, "sem.method": "voxel", "selection.n_points": 5000, "keypoints.first_pass": 0}  # one pass


def _scan_pair(yaw_deg: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    world_s = sample_scene(rng, 60_000)  # two independent samplings of one scene
    world_t = sample_scene(rng, 45_000)
    T_world_src = make_T(rotation_z(yaw_deg), [4.0, -3.0, 0.3])
    T_world_tgt = make_T(rotation_z(5.0), [-2.0, 1.0, 0.0])
    src = transform_points(invert_T(T_world_src), world_s)
    tgt = transform_points(invert_T(T_world_tgt), world_t)
    oracle = OracleColoring(T_world_src, seed=seed + 11)
    return src, tgt, invert_T(T_world_tgt) @ T_world_src, (oracle, oracle.with_pose(T_world_tgt))


@pytest.mark.parametrize("yaw", [90.0, 135.0, 180.0])
def test_oracle_pipeline_registers_large_rotations(yaw):
    src, tgt, T_gt, coloring = _scan_pair(yaw, seed=int(yaw))
    result = umereg.register(src, tgt, coloring=coloring, **FAST)
    rre, rte = registration_errors(result.T_target_source, T_gt)
    assert rre <= 1.5 and rte <= 0.6, (rre, rte)
    assert 0.0 <= result.confidence <= 1.0
    assert result.n_hypotheses > 100
    assert set(result.timings) >= {"sem", "coloring", "descriptors", "matching", "estimation", "selection", "refinement", "total"}


def test_geometric_coloring_registers_synthetic_pair():
    src, tgt, T_gt, _ = _scan_pair(120.0, seed=3)
    # default SEM ("auto": MLS surface for these unorganised clouds)
    result = umereg.register(src, tgt, n_keypoints=2500, **{"coloring.kind": "geometric"})
    rre, rte = registration_errors(result.T_target_source, T_gt)
    assert rre <= 1.5 and rte <= 0.6, (rre, rte)
    assert result.info["coloring"] == "geometric"


def test_default_coloring_is_the_shipped_network_for_outdoor_and_indoor():
    from umereg.coloring import GeometricColoring
    from umereg.coloring.learned import LearnedColoring
    from umereg.coloring.factory import GeometricFallbackWarning, make_coloring, packaged_weights
    from umereg.config import preset

    assert packaged_weights("outdoor") is not None, "src/umereg/weights/outdoor.pt must ship"
    coloring = make_coloring(preset("outdoor").coloring, "outdoor")
    assert isinstance(coloring, LearnedColoring)
    assert packaged_weights("indoor") is not None, "src/umereg/weights/indoor.pt must ship"
    indoor = make_coloring(preset("indoor").coloring, "indoor")
    assert isinstance(indoor, LearnedColoring) and indoor.voxel_size == pytest.approx(0.025)
    # presets without shipped weights fall back to the geometric coloring, with a warning
    assert packaged_weights("object") is None
    with pytest.warns(GeometricFallbackWarning, match="object"):
        fallback = make_coloring(preset("object").coloring, "object")
    assert isinstance(fallback, GeometricColoring)


def test_learned_weights_with_other_settings_than_trained_warn():
    import warnings

    from umereg.coloring.factory import packaged_weights
    from umereg.config import preset
    from umereg.pipeline import Registrar, WeightsSettingsWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", WeightsSettingsWarning)
        Registrar(preset("indoor"))  # the shipped pairs agree: no warning
        Registrar(preset("outdoor"))
    indoor = str(packaged_weights("indoor"))
    with pytest.warns(WeightsSettingsWarning, match=r"SEM voxel .* 0.3 m, the weights were trained with 0.025 m"):
        Registrar(preset("outdoor").with_overrides(**{"coloring.kind": "learned", "coloring.weights": indoor}))
    with pytest.warns(WeightsSettingsWarning, match=r"descriptor radius .* 0.417 m, .* 0.3 m"):
        Registrar(preset("indoor").with_overrides(**{"descriptor.radius": 0.417}))


def test_far_from_origin_coordinates_keep_precision():
    """UTM-like offsets (10^6 m) give the same answer as the same clouds near the origin."""
    src, tgt, T_gt, coloring = _scan_pair(100.0, seed=5)
    base = umereg.register(src, tgt, coloring=coloring, **FAST)
    o_s = np.array([512_345.678, 5_432_109.876, 123.4])
    o_t = np.array([512_300.111, 5_432_150.222, 120.9])
    shifted = [c.with_pose(c.T_world_cloud @ translation_T(-o)) for c, o in zip(coloring, (o_s, o_t))]
    far = umereg.register(src + o_s, tgt + o_t, coloring=tuple(shifted), **FAST)
    # RTE is frame-dependent (a 0.01 deg error moves an origin 10^6 m away by metres), so
    # compare where the source points land. float32 anywhere on the way would quantise
    # these coordinates to 0.5 m; the voxel grid shifts with the offset, so the two runs
    # sample slightly different SEM points and agree to ICP precision, not bit for bit.
    T_gt_far = translation_T(o_t) @ T_gt @ translation_T(-o_s)
    rre, _ = registration_errors(far.T_target_source, T_gt_far)
    assert rre <= 1.5
    pts = src[::100] + o_s
    err_far = np.linalg.norm(transform_points(far.T_target_source, pts) - transform_points(T_gt_far, pts), axis=1)
    err_near = np.linalg.norm(transform_points(base.T_target_source, src[::100]) - transform_points(T_gt, src[::100]), axis=1)
    assert err_far.max() < 0.2 and err_near.max() < 0.2
    expected = translation_T(o_t) @ base.T_target_source @ translation_T(-o_s)
    assert np.abs(transform_points(far.T_target_source, pts) - transform_points(expected, pts)).max() < 0.1


def test_deterministic_for_a_seed():
    src, tgt, _, coloring = _scan_pair(90.0, seed=7)
    a = umereg.register(src, tgt, coloring=coloring, seed=3, **FAST)
    b = umereg.register(src, tgt, coloring=coloring, seed=3, **FAST)
    # equal up to the summation order of multi-threaded reductions
    np.testing.assert_allclose(a.T_target_source, b.T_target_source, atol=1e-9)


def test_nan_rows_are_dropped_with_a_counting_warning():
    src, tgt, T_gt, coloring = _scan_pair(90.0, seed=8)
    dirty = src.copy()
    dirty[::50] = np.nan
    with pytest.warns(UserWarning, match=r"dropped 1200 of 60000"):
        result = umereg.register(dirty, tgt, coloring=coloring, **FAST)
    rre, rte = registration_errors(result.T_target_source, T_gt)
    assert rre <= 1.5 and rte <= 0.6


@pytest.mark.parametrize(
    "make, error, match",
    [
        (lambda: np.zeros((0, 3)), InputError, "empty"),
        (lambda: np.full((500, 3), np.nan), InputError, "finite"),
        (lambda: np.random.default_rng(0).uniform(-20, 20, size=(30, 3)), DegenerateInputError, "at least"),
        (lambda: np.outer(np.linspace(0, 50, 5000), [1.0, 0.5, 0.1]), DegenerateInputError, "line"),
        (lambda: np.zeros((5000, 3)), DegenerateInputError, "spans less"),
        (lambda: np.zeros((100, 2)), InputError, "3"),
    ],
)
def test_bad_input_is_a_clear_error(make, error, match):
    _, tgt, _, _ = _scan_pair(90.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(error, match=match):
            umereg.register(make(), tgt, **FAST)


def test_unknown_override_and_preset():
    with pytest.raises(InputError, match="unknown option"):
        umereg.register(np.zeros((10, 3)), np.zeros((10, 3)), no_such_option=1)
    with pytest.raises(InputError, match="unknown preset"):
        umereg.register(np.zeros((10, 3)), np.zeros((10, 3)), preset="underwater")
