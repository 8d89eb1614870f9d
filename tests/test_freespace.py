"""umereg.freespace: free-space violations of an answer (a right transform puts no surface in
the space the other scan saw empty; a wrong one does), their symmetry, degenerate inputs,
their cost, and the signals in ``pipeline._signals`` / ``umereg.trust``."""

import math
import time

import numpy as np
import pytest

from umereg.freespace import SIGNALS, FreeSpaceConfig, free_space, range_image, tilt_deg, violations
from umereg.geometry import invert_T, make_T, rotation_z, voxel_downsample

D = 0.2  # outdoor ICP distance


@pytest.fixture(scope="module")
def sim_pair():
    """A simulated HDL-32 pair 8 m apart, voxelised at 0.3 m like PreparedCloud.icp (sensor at each origin)."""
    from umereg.sim import simulate_pair

    src, tgt, T = simulate_pair(world_seed=3, sensor="hdl32", distance_m=8.0, yaw_deg=0.0, seed=1)
    vs = voxel_downsample(src[:, :3].astype(np.float64), 0.3)[0]
    vt = voxel_downsample(tgt[:, :3].astype(np.float64), 0.3)[0]
    return vs, vt, T


def _fs(src, tgt, T, **kw):
    return free_space(src, tgt, T, np.zeros(3), np.zeros(3), D, **kw)


def test_right_transform_has_almost_no_violations(sim_pair):
    src, tgt, T = sim_pair
    s = _fs(src, tgt, T)
    assert set(s) == set(SIGNALS)
    assert s["freespace_violation"] < 0.01 and s["freespace_violation_reverse"] < 0.01, s
    assert s["freespace_seen"] > 0.8 and s["freespace_seen_reverse"] > 0.8, s


@pytest.mark.parametrize("wrong", [make_T(rotation_z(180.0), np.zeros(3)), make_T(np.eye(3), [10.0, 0.0, 0.0]),
                                   make_T(rotation_z(35.0), [0.0, 4.0, 0.0])], ids=["yaw180", "shift10m", "yaw35"])
def test_wrong_transform_has_many_violations(sim_pair, wrong):
    src, tgt, T = sim_pair
    right = _fs(src, tgt, T)
    s = _fs(src, tgt, wrong @ T)  # the right answer followed by a wrong motion in the target frame
    for key in ("freespace_violation", "freespace_violation_reverse"):
        assert s[key] > 0.04, (key, s)
        assert s[key] > 10 * max(right[key], 1e-3), (key, s, right)


def test_upside_down_answer_is_seen_by_its_tilt(sim_pair):
    """The free-space test's blind spot: a scan turned upside down onto the other's ground
    (roll 180 deg, the ground planes made to coincide) hides everything it saw above its
    ground below the other's ground, where neither sensor sees; ``tilt_deg`` flags it."""
    from umereg.sim.sensors import get_sensor

    src, tgt, T = sim_pair
    h = get_sensor("hdl32").mount_height
    flip = make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, -2.0 * h])  # z -> -z - 2h: the ground z = -h stays
    right, s = _fs(src, tgt, T), _fs(src, tgt, T @ flip)
    assert right["tilt_deg"] < 5.0
    assert s["tilt_deg"] > 170.0
    assert s["freespace_violation"] < 0.01 and s["freespace_violation_reverse"] < 0.01, s  # blind to it (0 here)
    assert tilt_deg(make_T(rotation_z(70.0), [3.0, 1.0, 0.0])) == pytest.approx(0.0, abs=1e-9)  # yaw is not tilt
    assert math.isnan(tilt_deg(np.full((4, 4), np.nan)))


def test_symmetric(sim_pair):
    """Swapping the clouds (and inverting T) swaps the two sides exactly."""
    src, tgt, T = sim_pair
    sensor_s, sensor_t = np.array([0.5, -0.2, 0.1]), np.array([-1.0, 0.3, 0.0])
    W = make_T(rotation_z(20.0), [1.0, 2.0, 0.0]) @ T
    a = free_space(src, tgt, W, sensor_s, sensor_t, D)
    b = free_space(tgt, src, invert_T(W), sensor_t, sensor_s, D)
    assert a["freespace_violation"] == pytest.approx(b["freespace_violation_reverse"], abs=1e-9)
    assert a["freespace_violation_reverse"] == pytest.approx(b["freespace_violation"], abs=1e-9)
    assert a["freespace_seen"] == pytest.approx(b["freespace_seen_reverse"], abs=1e-9)


def test_frame_shift_invariant(sim_pair):
    """Moving both clouds (and their sensors) into other frames, as the pipeline's local frames do, changes nothing."""
    src, tgt, T = sim_pair
    os_, ot = np.array([3.0, -7.0, 1.0]), np.array([-20.0, 5.0, -2.0])
    a = _fs(src, tgt, T)
    Tl = make_T(np.eye(3), -ot) @ T @ make_T(np.eye(3), os_)
    b = free_space(src - os_, tgt - ot, Tl, -os_, -ot, D, config=FreeSpaceConfig(max_points=10**9))
    c = _fs(src, tgt, T, config=FreeSpaceConfig(max_points=10**9))
    for k in SIGNALS:
        assert b[k] == pytest.approx(c[k], abs=2e-3), k
    assert a["freespace_violation"] == pytest.approx(c["freespace_violation"], abs=5e-3)  # a subsample of the same


def test_occluded_points_are_not_violations():
    """A wall behind the other scan's wall is hidden (no violation); one in front of it violates."""
    rng = np.random.default_rng(0)
    yz = rng.uniform([-5, -1], [5, 3], size=(4000, 2))
    wall = lambda x: np.column_stack([np.full(len(yz), x), yz])  # noqa: E731  a wall at distance x ahead
    img = range_image(wall(10.0), np.zeros(3), D)
    assert np.isfinite(img).sum() > 0 and np.isinf(img).sum() > 0  # returns ahead, nothing elsewhere
    v_behind, seen = violations(wall(14.0), np.eye(4), np.zeros(3), img, D)
    assert v_behind == 0.0 and seen > 0.5
    v_front, _ = violations(wall(6.0), np.eye(4), np.zeros(3), img, D)
    assert v_front > 0.9
    v_near, _ = violations(wall(9.7), np.eye(4), np.zeros(3), img, D)  # within the margin
    assert v_near == 0.0
    # points where the other scan saw nothing (behind the sensor) are unseen: no evidence
    v, seen = violations(wall(-6.0), np.eye(4), np.zeros(3), img, D)
    assert seen == 0.0 and math.isnan(v)


def test_empty_and_degenerate_inputs(sim_pair):
    src, tgt, T = sim_pair
    empty = np.zeros((0, 3))
    shares = [k for k in SIGNALS if k != "tilt_deg"]
    for a, b in ((empty, tgt), (src, empty), (empty, empty)):
        s = _fs(a, b, T)
        assert set(s) == set(SIGNALS) and all(math.isnan(s[k]) for k in shares), s
        assert s["tilt_deg"] == pytest.approx(tilt_deg(T))  # the answer's tilt needs no points
    for TT in (np.full((4, 4), np.nan), np.eye(3)):
        assert all(math.isnan(v) for v in _fs(src, tgt, TT).values())
    assert all(math.isnan(free_space(src, tgt, T, np.zeros(3), np.zeros(3), 0.0)[k]) for k in shares)
    one = np.array([[5.0, 0.0, 0.0]])
    s = _fs(one, one, np.eye(4))  # a single point: seen, on the surface
    assert s["freespace_violation"] == 0.0 and s["freespace_seen"] == 1.0
    s = _fs(np.zeros((10, 3)), tgt, T)  # every point at the sensor: inside the blind zone, nothing seen
    assert math.isnan(s["freespace_violation_reverse"]) and s["freespace_seen_reverse"] == 0.0
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        _fs(np.zeros((5, 2)), tgt, T)


def test_runtime_is_small(sim_pair):
    src, tgt, T = sim_pair
    _fs(src, tgt, T)  # compiled / loaded from the cache
    t0 = time.perf_counter()
    for _ in range(5):
        _fs(src, tgt, T)
    per_pair = (time.perf_counter() - t0) / 5
    assert per_pair < 0.1, f"{1000 * per_pair:.1f} ms per pair"  # ~3 ms on one core; generous for loaded CI


def test_trust_uses_the_fallback_without_free_space_signals():
    """The outdoor coefficients' free-space features need the signals; without them the
    fallback model (fitted without those features) answers, so old signals still work."""
    from umereg.trust import OPTIONAL, TrustModel, assess, features, load_model

    model = load_model("outdoor")
    sig = {"score": 1.2, "score_runner_up": 0.0, "score_margin": 1.0, "agreement": 1.0, "icp_move_deg": 0.3,
           "icp_move_m": 0.2, "fitness@0.2": 0.6, "fitness@0.6": 0.85, "fitness@1": 0.9, "inlier_rmse": 0.11,
           "fitness_reverse": 0.6}
    f = features(sig, 1)  # no free-space signals (e.g. signals of an older version)
    assert all(math.isnan(f[n]) for n in OPTIONAL)
    p, v = assess(sig, 1)
    if any(n in OPTIONAL for n in model.features):
        assert model.fallback is not None and not set(OPTIONAL) & set(model.fallback.features)
        assert (p, v) == model.fallback.evaluate(sig, 1)
        assert 0.0 <= p <= 1.0 and v in ("ok", "uncertain", "fail")
        # with the signals: lower p for more violations (signs bounded)
        full = {**sig, "freespace_seen": 0.95, "freespace_seen_reverse": 0.95, "tilt_deg": 1.0}
        ps = [model.probability({**full, "freespace_violation": x, "freespace_violation_reverse": x}, 1)
              for x in (0.0, 0.005, 0.02, 0.08, 0.3)]
        assert all(b <= a + 1e-12 for a, b in zip(ps, ps[1:])), ps
        assert ps[0] > ps[-1]
        good = {**full, "freespace_violation": 0.001, "freespace_violation_reverse": 0.001}
        assert model.probability({**good, "tilt_deg": 178.0}, 1) <= model.probability(good, 1)
        nan_sig = {**good, "freespace_violation": float("nan")}
        assert assess(nan_sig, 1) == model.fallback.evaluate(sig, 1)
    # a model with the optional features and no fallback says "unknown" without them
    names = ["logit_fitness", "logit_freespace_violation"]
    m = TrustModel.from_dict({"features": names, "coef": [1.0, -1.0], "intercept": 0.0, "mean": [0.0, 0.0],
                              "scale": [1.0, 1.0], "thresholds": {"ok": 0.9, "fail": 0.1}})
    p, v = m.evaluate(sig, 1)
    assert math.isnan(p) and v == "unknown"
    assert 0.0 < m.probability({**sig, "freespace_violation": 0.01}, 1) < 1.0


def test_pipeline_signals_have_free_space_outdoors_only():
    """``_signals`` adds the four free-space signals for the outdoor preset (a right answer:
    ~no violation), not for presets without a single sensor origin."""
    import umereg
    from umereg.metrics import registration_errors
    from umereg.sim import simulate_pair

    assert umereg.preset("outdoor").sensor_frame
    assert not umereg.preset("indoor").sensor_frame and not umereg.preset("object").sensor_frame
    src, tgt, T = simulate_pair(world_seed=3, sensor="hdl32", distance_m=8.0, seed=0)
    fast = {"coloring.kind": "geometric", "keypoints.n_keypoints": 800, "keypoints.first_pass": 0,
            "matching.n_hypotheses": 800, "n_threads": 1}
    cfg = umereg.preset("outdoor").with_overrides(**fast)
    reg = umereg.Registrar(cfg)
    s, t = reg.prepare(src[:, :3], role="source"), reg.prepare(tgt[:, :3], role="target")
    res = reg.register(s, t)
    sig = res.info["signals"]
    assert set(SIGNALS) <= set(sig)
    rre, rte = registration_errors(res.T_target_source, T)
    assert rre <= 1.5 and rte <= 0.6, (rre, rte)
    assert sig["freespace_violation"] < 0.02 and sig["freespace_violation_reverse"] < 0.02, sig
    assert 0.0 <= res.p_correct <= 1.0
    # the same clouds, declared not to be in their sensor frame (e.g. given in a map frame)
    other = umereg.Registrar(cfg.with_overrides(sensor_frame=False))
    res2 = other.register(src[:, :3], tgt[:, :3])
    assert not set(SIGNALS) & set(res2.info["signals"])
