"""PC-FCHT selection picks the ground-truth hypothesis among thousands of random decoys."""

import numpy as np
import pytest

from umereg.coloring.oracle import OracleColoring
from umereg.config import SelectionConfig
from umereg.geometry import invert_T, make_T, random_rotation, rotation_z, transform_points
from umereg.matching import draw_matches, match, sample_softmax, search_matches
from umereg.selection import FeatureCorrelationScorer, select
from scenes import sample_scene


def test_selection_finds_truth_among_decoys():
    rng = np.random.default_rng(0)
    world_s = sample_scene(rng, 40_000, extent=30)
    world_t = sample_scene(rng, 40_000, extent=30)
    T_ws = make_T(rotation_z(140), [4, 2, 0])
    src = transform_points(invert_T(T_ws), world_s)
    tgt = world_t
    oracle = OracleColoring(T_ws, seed=5)
    f_s = oracle(src)
    f_t = oracle.with_pose(np.eye(4))(tgt)
    n = 3000
    R = np.stack([random_rotation(rng) for _ in range(n)])
    t = rng.uniform(-20, 20, size=(n, 3))
    truth = 1234
    R[truth], t[truth] = T_ws[:3, :3], T_ws[:3, 3]
    cfg = SelectionConfig(n_points=4000, coarse_points=300, refine_top=20)
    scorer = FeatureCorrelationScorer(src, f_s, tgt, f_t, cfg, np.random.default_rng(1))
    result = select(scorer, R, t)
    assert result.best == truth
    assert 0.0 < result.confidence <= 1.0
    # a selection extending an earlier one over the first hypotheses is the same as from scratch
    for m in (1000, 2000, n):
        prior = select(scorer, R[:m], t[:m])
        again = select(scorer, R, t, prior=prior)
        assert again.best == result.best and again.confidence == result.confidence
        np.testing.assert_array_equal(again.scores, result.scores)
        np.testing.assert_array_equal(again.refined, result.refined)
        np.testing.assert_array_equal(again.coarse, result.coarse)
    with pytest.raises(ValueError, match="prior selection has"):
        select(scorer, R[:10], t[:10], prior=result)


def test_softmax_sampling_is_seeded_without_replacement_and_prefers_small_distances():
    d = np.linspace(0, 1.5, 1000)
    a = sample_softmax(d, 100, 0.05, np.random.default_rng(3))
    b = sample_softmax(d, 100, 0.05, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a)) == 100
    assert np.median(d[a]) < 0.2


def test_matchers_agree_on_clean_permutation():
    rng = np.random.default_rng(4)
    from umereg.ume.distance import grassmann_bases, projection_vectors

    v = projection_vectors(grassmann_bases(rng.normal(size=(200, 32, 4))))
    perm = rng.permutation(200)
    for method in ("nn_softmax", "mutual_nn", "hungarian"):
        s, t, d = match(v, v[perm], method=method, n=50, rng=np.random.default_rng(0))
        assert len(s) == 50
        np.testing.assert_array_equal(perm[t], s)
        assert np.all(d < 1e-2)  # float32 projection vectors: d near 0 resolves to ~3e-3


def test_draws_from_one_search_are_nested_and_equal_match():
    """A pass retried with more hypotheses draws again from the same search: its first n
    matches are exactly the smaller draw, and a draw equals match() with the same seed."""
    rng = np.random.default_rng(5)
    from umereg.ume.distance import grassmann_bases, projection_vectors

    v_s = projection_vectors(grassmann_bases(rng.normal(size=(300, 32, 4))))
    v_t = projection_vectors(grassmann_bases(rng.normal(size=(250, 32, 4))))
    for method in ("nn_softmax", "mutual_nn", "hungarian"):
        found = search_matches(v_s, v_t, method=method)
        small = draw_matches(found, n=40, rng=np.random.default_rng(9))
        large = draw_matches(found, n=300, rng=np.random.default_rng(9))
        ref = match(v_s, v_t, method=method, n=40, rng=np.random.default_rng(9))
        for a, b, c in zip(small, large, ref):
            np.testing.assert_array_equal(a, b[:40])
            np.testing.assert_array_equal(a, c)
    with pytest.raises(ValueError, match="unknown matching method"):
        search_matches(v_s, v_t, method="nearest")
