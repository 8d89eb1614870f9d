"""umereg.verification: an unsure answer's candidates are refined, tested against both scans'
free space and for a flip, and the best-scored one that passes wins; the pipeline runs it
only for unsure single-viewpoint pairs, and an answer that stands is the unverified one."""

import numpy as np
import pytest

from umereg.config import VerificationConfig, preset
from umereg.geometry import make_T, rotation_z
from umereg.metrics import registration_errors
from umereg.refinement import prepare_icp, wide_icp
from umereg.verification import verify

D = 0.2  # outdoor ICP distance
CFG = VerificationConfig()


@pytest.fixture(scope="module")
def scans():
    """A simulated HDL-32 pair 8 m apart (sensor at each origin), prepared for ICP at 0.3 m."""
    from umereg.sim import simulate_pair

    src, tgt, T = simulate_pair(world_seed=3, sensor="hdl32", distance_m=8.0, yaw_deg=0.0, seed=1)
    return prepare_icp(src[:, :3].astype(np.float64), 0.3), prepare_icp(tgt[:, :3].astype(np.float64), 0.3), T


class FixedScorer:
    """A stand-in PC-FCHT scorer whose score is a fixed function of the translation (so a
    test decides which candidate the score prefers)."""

    class config:
        fine_points = 1000

    def __init__(self, prefer):
        self.prefer = np.asarray(prefer, dtype=np.float64)
        self.calls = []

    def score(self, R, t, n_points=None):
        self.calls.append(len(R))
        return -np.linalg.norm(np.asarray(t) - self.prefer, axis=1)


def _verify(cands, source, target, scorer, **kw):
    return verify(np.stack(cands), source, target, scorer, np.zeros(3), np.zeros(3), D, CFG.model_copy(update=kw))


def test_the_wide_icp_brings_a_near_hypothesis_into_the_basin(scans):
    source, target, T = scans
    near = make_T(rotation_z(6.0), [2.0, -1.5, 0.0]) @ T
    assert registration_errors(near, T)[0] > 5.0
    moved = wide_icp(source, target, near, CFG.voxel_size, CFG.correspondences, CFG.max_iterations)
    rre, rte = registration_errors(moved, T)
    assert rre < 1.5 and rte < 0.6, (rre, rte)


def test_free_space_overrules_a_score_that_prefers_a_wrong_answer(scans):
    """The road the other way and a 15 m shift score best here, but they put one scan's
    surfaces in the other's free space; the right answer (given 3 deg / 1 m off) wins."""
    source, target, T = scans
    wrong_yaw = make_T(rotation_z(180.0), np.zeros(3)) @ T
    wrong_shift = make_T(np.eye(3), [15.0, 0.0, 0.0]) @ T
    near = make_T(rotation_z(3.0), [1.0, 0.5, 0.0]) @ T
    scorer = FixedScorer(prefer=wrong_shift[:3, 3])
    v = _verify([wrong_yaw, wrong_shift, near], source, target, scorer)
    assert v.T_target_source.shape == (3, 4, 4)
    assert v.passed.tolist() == [False, False, True], (v.violation, v.violation_reverse)
    assert v.best == 2
    rre, rte = registration_errors(v.T_target_source[2], T)
    assert rre < 1.5 and rte < 0.6
    assert np.isnan(v.exact[:2]).all() and np.isfinite(v.exact[2])  # only what passed is scored
    assert scorer.calls == [1]


def test_among_candidates_that_pass_the_best_scored_wins(scans):
    source, target, T = scans
    a = make_T(rotation_z(2.0), [0.5, 0.0, 0.0]) @ T
    b = make_T(rotation_z(-2.0), [0.0, 0.5, 0.0]) @ T
    for prefer in (a[:3, 3], b[:3, 3]):
        # both converge to the right answer; the fixed score of where each ended decides
        v = _verify([a, b], source, target, FixedScorer(prefer=prefer), answer_first=False)
        assert v.passed.all()
        assert v.best == int(np.argmax(v.exact))


def test_an_answer_that_passes_stands_and_nothing_else_is_refined(scans):
    """answer_first (the default): the answer (candidate 0) is tested first; when it passes it
    stands, even against a better-scored candidate, and the others are not refined."""
    source, target, T = scans
    answer = make_T(rotation_z(2.0), [0.5, 0.0, 0.0]) @ T
    other = make_T(rotation_z(-2.0), [0.0, 0.5, 0.0]) @ T
    scorer = FixedScorer(prefer=other[:3, 3])
    v = _verify([answer, other], source, target, scorer)
    assert v.best == 0 and v.passed.tolist() == [True, False]
    assert np.isfinite(v.T_target_source[0]).all() and np.isnan(v.T_target_source[1]).all()
    assert np.isnan(v.violation[1]) and np.isnan(v.exact).all() and scorer.calls == []  # nothing to rank
    wrong = make_T(rotation_z(180.0), np.zeros(3)) @ T  # a failing answer: the others are tried
    v = _verify([wrong, answer, other], source, target, FixedScorer(prefer=other[:3, 3]))
    assert v.passed.tolist() == [False, True, True] and v.best == 2


def test_a_flip_is_refused_by_its_tilt(scans):
    """Upside down onto the other's ground: no free-space violation, but a tilt > 90 deg."""
    from umereg.sim.sensors import get_sensor

    source, target, T = scans
    h = get_sensor("hdl32").mount_height
    flip = T @ make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, -2.0 * h])
    v = _verify([flip], source, target, FixedScorer(prefer=np.zeros(3)))
    assert v.tilt_deg[0] > 170.0
    assert not v.passed[0] and v.best == -1
    loose = _verify([flip], source, target, FixedScorer(prefer=np.zeros(3)), max_tilt_deg=180.0)
    assert loose.tilt_deg[0] > 170.0 and loose.best in (-1, 0)  # only the tilt limit was lifted


def test_nothing_passes_gives_no_choice_and_bad_input_is_refused(scans):
    source, target, T = scans
    wrong = make_T(rotation_z(180.0), np.zeros(3)) @ T
    v = _verify([wrong], source, target, FixedScorer(prefer=np.zeros(3)))
    assert v.best == -1 and not v.passed.any()
    with pytest.raises(ValueError, match="C, 4, 4"):
        verify(np.eye(4), source, target, FixedScorer(np.zeros(3)), np.zeros(3), np.zeros(3), D, CFG)
    with pytest.raises(ValueError, match="C >= 1"):
        verify(np.zeros((0, 4, 4)), source, target, FixedScorer(np.zeros(3)), np.zeros(3), np.zeros(3), D, CFG)


def test_the_config_section_scales_with_the_preset_and_is_validated():
    from umereg.errors import InputError

    out, ind = preset("outdoor"), preset("indoor")
    assert out.verification.enabled and out.sensor_frame
    assert not ind.sensor_frame and ind.verification.without_sensors  # indoor: re-ranking without free space
    assert ind.verification.voxel_size == pytest.approx(1.2 * 0.025 / 0.3)
    assert ind.verification.correspondences == pytest.approx(tuple(d * 0.025 / 0.3 for d in (3.0, 1.5)))
    for bad in ({"verification.max_violation": 1.5}, {"verification.top_k": 0}, {"verification.correspondences": ()}):
        with pytest.raises(InputError, match="verification"):
            out.with_overrides(**bad)


def test_without_sensors_every_candidate_is_refined_and_the_best_scored_wins(scans):
    """No sensor positions (fused fragments): no free-space or tilt test, the answer too is
    refined and scored, and answer_first does not apply - a flip can win if it scores best."""
    source, target, T = scans
    answer = make_T(rotation_z(2.0), [0.5, 0.0, 0.0]) @ T
    other = make_T(rotation_z(-2.0), [0.0, 0.5, 0.0]) @ T
    wrong = make_T(rotation_z(180.0), np.zeros(3)) @ T
    for prefer, winner in ((other, 1), (answer, 0), (wrong, 2)):
        scorer = FixedScorer(prefer=prefer[:3, 3])
        v = verify(np.stack([answer, other, wrong]), source, target, scorer, None, None, D, CFG)
        assert v.passed.all() and np.isfinite(v.exact).all() and scorer.calls == [3]
        assert np.isnan(v.violation).all() and np.isnan(v.tilt_deg).all()
        assert v.best == int(np.argmax(v.exact))
        if winner < 2:  # the two near starts converge to the truth
            rre, rte = registration_errors(v.T_target_source[winner], T)
            assert rre < 1.5 and rte < 0.6
    with pytest.raises(ValueError, match="both sensor positions or neither"):
        verify(np.stack([answer]), source, target, scorer, np.zeros(3), None, D, CFG)


class CloseScorer(FixedScorer):
    """Positive scores, highest at the preferred translation and falling slowly from it (as
    PC-FCHT scores of a right and a wrong answer can be close)."""

    def score(self, R, t, n_points=None):
        return 1.0 / (1.0 - 0.01 * super().score(R, t, n_points))


def test_without_sensors_the_interior_test_outweighs_a_slightly_better_score(scans):
    """The scan turned 180 deg scores a little better than the right answer, but lays the
    street across the other scan's interior: weighed by the interior shares, the right one
    wins; without the interior test the score alone decides."""
    source, target, T = scans
    right = make_T(rotation_z(2.0), [0.5, 0.0, 0.0]) @ T
    turned = make_T(rotation_z(180.0), np.zeros(3)) @ T
    moved = wide_icp(source, target, turned, CFG.voxel_size, CFG.correspondences, CFG.max_iterations)
    prefer = moved[:3, 3] + np.array([0.0, 0.0, 0.5])  # near where the turned one ends: it scores better
    cands = np.stack([right, turned])
    off = verify(cands, source, target, CloseScorer(prefer), None, None, D, CFG.model_copy(update={"interior": False}))
    on = verify(cands, source, target, CloseScorer(prefer), None, None, D, CFG)
    assert off.best == 1 and off.exact[1] > off.exact[0] and off.interior[1, 0] != off.interior[1, 0]  # NaN: off
    assert on.best == 0, on.interior
    assert on.interior[1].max() > on.interior[0].max() + 0.05


@pytest.fixture(scope="module")
def unsure():
    """The Registrar test scene with agreement boxes so small that every pass is unsure."""
    from umereg.pipeline import Registrar
    from test_pipeline import FAST, _scan_pair

    src, tgt, T_gt, coloring = _scan_pair(150.0, seed=7)
    over = {**FAST, "keypoints.first_pass": 800, "matching.first_pass_hypotheses": 200,
            "matching.n_hypotheses": 500, "matching.third_pass_hypotheses": 0,
            "selection.agree_rre_deg": 1e-3, "selection.agree_rte_m": 1e-3}
    cfg = preset("outdoor").with_overrides(**over)
    return src, tgt, T_gt, cfg, coloring


def test_the_pipeline_verifies_an_unsure_pair_and_an_answer_that_stands_is_unchanged(unsure):
    from umereg.pipeline import Registrar

    src, tgt, T_gt, cfg, coloring = unsure
    on = Registrar(cfg, coloring=coloring).register(src, tgt, diagnostics=True)
    off = Registrar(cfg.with_overrides(**{"verification.enabled": False}), coloring=coloring).register(src, tgt)
    v = on.info["verification"]
    assert "verification" not in off.info and "verification" in on.timings
    # candidates: the answer, then up to top_k per pass (two passes here), each counted once
    assert 2 <= v["candidates"] <= 1 + 2 * cfg.verification.top_k
    assert 0 <= v["passed"] <= v["candidates"]
    for r in (on, off):
        rre, rte = registration_errors(r.T_target_source, T_gt)
        assert rre <= 1.5 and rte <= 0.6, (rre, rte)
    assert not v["changed"] or v["replaced"]  # a changed answer is a replaced one (in another basin)
    if not v["replaced"]:
        # (ICP's threaded sums differ in the last bits from run to run: ~1e-19 here)
        np.testing.assert_allclose(on.T_target_source, off.T_target_source, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(on.T_target_source_coarse, off.T_target_source_coarse)
        assert on.score == off.score and on.p_correct == pytest.approx(off.p_correct, abs=1e-9)
    else:
        assert v["chosen"]["exact"] == on.score


def test_a_replaced_answer_is_the_chosen_candidate_refined(unsure, monkeypatch):
    """Force the verification to pick another candidate: the result's coarse transform is
    that candidate's hypothesis, its answer pass is the candidate's pass, and its score the
    candidate's exact score."""
    import umereg.pipeline as pl
    from umereg.geometry import translation_T
    from umereg.verification import VerificationResult

    src, tgt, T_gt, cfg, coloring = unsure
    real = pl.verify

    def pick_last(T_candidates, *args, **kw):
        v = real(T_candidates, *args, **kw)
        n = len(T_candidates)
        passed = np.zeros(n, bool)
        passed[-1] = True
        return VerificationResult(v.T_target_source, np.where(passed, 1.0, np.nan), v.violation,
                                  v.violation_reverse, v.tilt_deg, passed, n - 1)

    monkeypatch.setattr(pl, "verify", pick_last)
    r = pl.Registrar(cfg, coloring=coloring).register(src, tgt, diagnostics=True)
    v = r.info["verification"]
    assert v["replaced"] and v["chosen"]["exact"] == 1.0 == r.score
    passes = r.diagnostics["passes"]
    last = passes[v["chosen"]["pass"] - 1]
    assert r.info["answer_pass"] == v["chosen"]["pass"]
    order = np.argsort(-last["chosen"].coarse, kind="stable")
    j = order[v["chosen"]["coarse_rank"]]
    coarse = translation_T(last["target"].origin) @ make_T(last["R"][j], last["t"][j]) @ translation_T(-last["source"].origin)
    np.testing.assert_allclose(r.T_target_source_coarse, coarse, atol=1e-9)
    assert 0.0 <= r.confidence <= 1.0
