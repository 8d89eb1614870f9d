"""The Registrar: clouds prepared once and reused give exactly the one-call results."""

import threading

import numpy as np
import pytest

import umereg
from umereg.config import preset
from umereg.errors import InputError
from umereg.metrics import registration_errors
from umereg.pipeline import PreparedCloud, Registrar
from test_pipeline import FAST, _scan_pair


@pytest.fixture(scope="module")
def scene():
    src, tgt, T_gt, coloring = _scan_pair(150.0, seed=7)
    cfg = preset("outdoor").with_overrides(**FAST)
    return src, tgt, T_gt, Registrar(cfg, coloring=coloring)


def test_prepared_clouds_give_the_one_call_result(scene):
    src, tgt, T_gt, reg = scene
    direct = reg.register(src, tgt)
    a = reg.prepare(src, "source", role="source")
    b = reg.prepare(tgt, "target", role="target")
    assert isinstance(a, PreparedCloud) and "keypoints" in repr(a)
    first = reg.register(a, b)
    sides = {k: id(v) for c in (a, b) for k, v in c._selection.items()}
    again = reg.register(a, b)  # lazily built selection sides are reused
    assert sides and sides == {k: id(v) for c in (a, b) for k, v in c._selection.items()}
    for r in (first, again):
        # the same hypothesis is chosen; ICP's threaded sums may differ in the last bit
        np.testing.assert_array_equal(r.T_target_source_coarse, direct.T_target_source_coarse)
        np.testing.assert_allclose(r.T_target_source, direct.T_target_source, rtol=0, atol=1e-9)
        assert r.score == direct.score and r.confidence == direct.confidence
    rre, rte = registration_errors(first.T_target_source, T_gt)
    assert rre <= 1.5 and rte <= 0.6
    # a pair of prepared clouds does no per-cloud work
    assert "sem" not in first.timings and "coloring" not in first.timings
    assert first.info["prepare_timings"][0]["sem"] > 0


def test_with_keypoints_is_exactly_a_smaller_preparation(scene):
    src, tgt, _, reg = scene
    a = reg.prepare(src, role="source")
    small_reg = Registrar(reg.config.with_overrides(n_keypoints=1000), coloring=reg.colorings)
    a_small = small_reg.prepare(src, role="source")
    view = a.with_keypoints(1000)
    np.testing.assert_array_equal(view.keypoints, a_small.keypoints)
    np.testing.assert_array_equal(view.descriptors, a_small.descriptors)
    with pytest.raises(InputError, match="only"):
        a.with_keypoints(10**6)


def test_a_cloud_prepared_with_other_settings_is_refused(scene):
    src, tgt, _, reg = scene
    other = Registrar(reg.config.with_overrides(**{"descriptor.radius": 3.0}), coloring=reg.colorings)
    a = other.prepare(src)
    with pytest.raises(InputError, match="descriptor"):
        reg.register(a, tgt)
    # per-pair settings may differ
    per_pair = Registrar(reg.config.with_overrides(n_hypotheses=500), coloring=reg.colorings)
    assert per_pair.register(reg.prepare(src, role="source"), tgt).n_hypotheses == 500


def test_threads_share_prepared_clouds_and_agree(scene):
    src, tgt, _, reg = scene
    a = reg.prepare(src, role="source")
    b = reg.prepare(tgt, role="target")
    results = [None] * 3

    def work(i):
        results[i] = reg.register(a, b).T_target_source

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results[1:]:
        np.testing.assert_allclose(r, results[0], rtol=0, atol=1e-9)


def test_pipeline_name_is_kept():
    assert umereg.Pipeline is Registrar


def test_descriptors_made_on_demand_equal_the_one_shot_ones(scene):
    src, tgt, _, reg = scene
    lazy = Registrar(reg.config.with_overrides(**{"keypoints.first_pass": 600}), coloring=reg.colorings)
    a_lazy = lazy.prepare(src, role="source")
    assert a_lazy.n_described == 600
    a_lazy.ensure_keypoints(reg.config.keypoints.n_keypoints)
    a = reg.prepare(src, role="source")
    np.testing.assert_array_equal(a_lazy.keypoints, a.keypoints)
    np.testing.assert_array_equal(a_lazy.descriptors, a.descriptors)


def test_two_passes_accept_an_agreed_first_answer_or_go_on(scene):
    src, tgt, T_gt, reg = scene
    over = {"keypoints.first_pass": 800, "matching.first_pass_hypotheses": 400}
    always = Registrar(reg.config.with_overrides(**over, **{"selection.accept_confidence": 0.0}), coloring=reg.colorings)
    never = Registrar(reg.config.with_overrides(**over, **{"selection.accept_confidence": 1.0}), coloring=reg.colorings)
    one = always.register(src, tgt)
    assert one.info["passes"] == 1 and one.n_hypotheses == 400
    assert one.info["n_keypoints"][0] <= 800
    two = never.register(src, tgt)
    if two.confidence < 1.0:  # a perfect first pass is accepted even at 1.0
        assert two.info["passes"] == 2 and two.n_hypotheses == 400 + reg.config.matching.n_hypotheses
    for r in (one, two):
        rre, rte = registration_errors(r.T_target_source, T_gt)
        assert rre <= 1.5 and rte <= 0.6


def test_the_first_pass_scores_on_its_own_smaller_selection_sides(scene):
    src, tgt, _, reg = scene
    over = {"keypoints.first_pass": 800, "matching.first_pass_hypotheses": 400, "selection.n_points": 3000,
            "selection.first_pass_n_points": 1200, "selection.accept_confidence": 0.0}
    two = Registrar(reg.config.with_overrides(**over), coloring=reg.colorings)
    a = two.prepare(src, role="source")
    b = two.prepare(tgt, role="target")
    assert two.register(a, b).info["passes"] == 1
    # the accepted first pass built only its own sides, cut to its own count
    assert set(a._selection) == {("source", 1200)} and set(b._selection) == {("target", 1200)}
    assert len(a.selection_source(1200).points) <= 1200 < len(a.selection_source().points) <= 3000
    assert a.selection_source() is a.selection_source(3000)  # cached, the default count
    assert len(b.selection_target(1200).points) <= 1200


def test_one_thread_budget_prepares_the_clouds_one_after_the_other(scene, monkeypatch):
    # n_threads=1: no second thread for the other cloud (the two-cloud path would start one)
    import concurrent.futures

    src, tgt, _, reg = scene
    one = Registrar(reg.config.with_overrides(n_threads=1), coloring=reg.colorings)

    def no_pool(*a, **k):
        raise AssertionError("a thread pool was started with n_threads=1")

    monkeypatch.setattr(concurrent.futures, "ThreadPoolExecutor", no_pool)
    r = one.register(src, tgt)
    assert r.info["n_sem"][0] > 0 and np.all(np.isfinite(r.T_target_source))


def test_a_third_pass_retries_with_more_hypotheses_and_keeps_the_better_answer(scene):
    """When the second pass's answers disagree too, a third pass over the same keypoints with
    more hypotheses runs, and the better-scored winner of the two counts."""
    from umereg.geometry import make_T, translation_T

    src, tgt, T_gt, reg = scene
    # agreement boxes of 1 mm / 0.001 deg: no two hypotheses agree, so every pass is unsure
    over = {"keypoints.first_pass": 800, "matching.first_pass_hypotheses": 200, "matching.n_hypotheses": 500,
            "selection.agree_rre_deg": 1e-3, "selection.agree_rte_m": 1e-3,
            "verification.enabled": False}  # the passes' own answers (test_verification: with it)
    three = Registrar(reg.config.with_overrides(**over, **{"matching.third_pass_hypotheses": 2500}),
                      coloring=reg.colorings).register(src, tgt, diagnostics=True)
    passes = three.diagnostics["passes"]
    assert three.info["passes"] == 3 and len(passes) == 3
    n_third = len(passes[2]["R"])
    assert 500 < n_third <= min(2500, len(passes[1]["source"].keypoints))
    assert three.n_hypotheses == 200 + 500 + n_third
    winner = lambda p: float(p["chosen"].scores[p["chosen"].best])  # noqa: E731
    assert three.score == max(winner(passes[1]), winner(passes[2]))
    best = passes[1] if winner(passes[1]) > winner(passes[2]) else passes[2]
    src_origin, tgt_origin = best["source"].origin, best["target"].origin
    coarse = translation_T(tgt_origin) @ make_T(best["R"][best["chosen"].best], best["t"][best["chosen"].best]) \
        @ translation_T(-src_origin)
    np.testing.assert_allclose(three.T_target_source_coarse, coarse, atol=1e-9)
    rre, rte = registration_errors(three.T_target_source, T_gt)
    assert rre <= 1.5 and rte <= 0.6
    # off (0), or no more hypotheses than the second pass had: two passes
    for n in (0, 500):
        two = Registrar(reg.config.with_overrides(**over, **{"matching.third_pass_hypotheses": n}),
                        coloring=reg.colorings).register(src, tgt)
        assert two.info["passes"] == 2 and two.n_hypotheses == 700


def test_the_third_pass_reuses_the_second_and_gives_what_a_fresh_pass_gives(scene):
    """The third pass draws from the second's d_pF search and keeps its hypotheses and scores
    (the seeded draws are nested): the same hypotheses, scores and answer as a pass from scratch."""
    from umereg.pipeline import _Timer

    src, tgt, T_gt, reg = scene
    over = {"keypoints.first_pass": 800, "matching.first_pass_hypotheses": 200, "matching.n_hypotheses": 500,
            "selection.agree_rre_deg": 1e-3, "selection.agree_rte_m": 1e-3, "matching.third_pass_hypotheses": 2500}
    r = Registrar(reg.config.with_overrides(**over), coloring=reg.colorings)
    res = r.register(src, tgt, diagnostics=True)
    second, third = res.diagnostics["passes"][1:]
    assert third["search"] is second["search"] and third["scorer"] is second["scorer"]
    n2 = len(second["R"])
    np.testing.assert_array_equal(third["R"][:n2], second["R"])
    fresh = r._pair(second["source"], second["target"], 2500, _Timer(), 2, r.config.selection)
    assert fresh["search"] is not second["search"]
    for key in ("i_s", "i_t", "d_pf"):
        np.testing.assert_array_equal(third[key], fresh[key])
    np.testing.assert_allclose(third["R"], fresh["R"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(third["t"], fresh["t"], rtol=0, atol=1e-9)
    assert third["chosen"].best == fresh["chosen"].best
    np.testing.assert_array_equal(third["chosen"].refined, fresh["chosen"].refined)
    np.testing.assert_allclose(third["chosen"].scores, fresh["chosen"].scores, rtol=1e-12, atol=1e-15)


def test_selection_can_score_with_the_geometric_features_of_any_coloring(scene):
    # selection.features = "geometric": the hypotheses come from the coloring (here the
    # oracle), the PC-FCHT sides correlate the geometric coloring's features of the same points
    src, tgt, T_gt, reg = scene
    hybrid = Registrar(reg.config.with_overrides(**{"selection.features": "geometric"}), coloring=reg.colorings)
    geometric = Registrar(reg.config.with_overrides(**{"coloring.kind": "geometric"}))
    a, o = hybrid.prepare(src, role="source"), reg.prepare(src, role="source")
    g = geometric.prepare(src, role="source")
    np.testing.assert_array_equal(a.features, o.features)  # matching still uses the coloring
    np.testing.assert_array_equal(a.selection_source().features, g.selection_source().features)
    assert a.selection_source().features.shape != o.selection_source().features.shape or not np.array_equal(
        a.selection_source().features, o.selection_source().features)
    assert a.with_keypoints(500).selection_source() is a.selection_source()  # built once, shared by views
    assert callable(a.selection_features())  # only the side's rows are computed
    np.testing.assert_array_equal(o.selection_features(), o.features)
    r = hybrid.register(a, hybrid.prepare(tgt, role="target"))
    rre, rte = registration_errors(r.T_target_source, T_gt)
    assert rre <= 1.5 and rte <= 0.6
    with pytest.raises(InputError, match="other settings"):
        reg.register(a, reg.prepare(tgt, role="target"))
