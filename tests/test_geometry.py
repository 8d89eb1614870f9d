"""SE(3) helpers, voxel grid and radius neighbourhoods."""

import numpy as np
import pytest

from umereg.geometry import (
    KDTree, invert_T, make_T, project_to_SO3, radius_neighbours, random_rotation, rotation_angle_deg,
    rotation_z, transform_points, voxel_downsample,
)


def test_se3_roundtrip():
    rng = np.random.default_rng(0)
    T = make_T(random_rotation(rng), rng.normal(size=3))
    np.testing.assert_allclose(invert_T(T) @ T, np.eye(4), atol=1e-12)
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(invert_T(T), transform_points(T, p)), p, atol=1e-12)
    assert abs(rotation_angle_deg(rotation_z(77.0)) - 77.0) < 1e-9
    assert abs(rotation_angle_deg(random_rotation(rng, 135.0)) - 135.0) < 1e-9
    R = project_to_SO3(random_rotation(rng) + 1e-3 * rng.normal(size=(3, 3)))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) > 0


def test_voxel_downsample_one_per_voxel_and_snapping():
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 3, size=(5000, 3))
    out, idx = voxel_downsample(p, 0.5)
    keys = np.floor(p / 0.5).astype(int)
    assert len(out) == len(np.unique(keys, axis=0)) == 216
    np.testing.assert_array_equal(out, p[idx])
    snapped, idx2 = voxel_downsample(p, 0.5, snap_to_centre=True, seed=3)
    np.testing.assert_allclose((snapped / 0.5 - 0.5) % 1.0, 0.0, atol=1e-9)
    # seeded choice is deterministic and differs from the unseeded one
    again, idx3 = voxel_downsample(p, 0.5, seed=3)
    np.testing.assert_array_equal(idx2, idx3)


def test_voxel_downsample_far_from_origin_keeps_precision():
    rng = np.random.default_rng(2)
    p = rng.uniform(0, 10, size=(1000, 3)) + [4.5e5, 5.5e6, 100.0]
    out, idx = voxel_downsample(p, 0.3)
    np.testing.assert_array_equal(out, p[idx])
    snapped, _ = voxel_downsample(p, 0.3, snap_to_centre=True)
    assert np.all(np.abs(snapped - (np.floor(snapped / 0.3) + 0.5) * 0.3) < 1e-6)


def test_radius_neighbours_against_brute_force():
    rng = np.random.default_rng(3)
    p = rng.uniform(-5, 5, size=(3000, 3))
    q = rng.uniform(-6, 6, size=(200, 3))
    idx, cnt = radius_neighbours(p, q, 1.3, max_nn=10_000)
    d = np.linalg.norm(q[:, None] - p[None], axis=2)
    for i in range(len(q)):
        expect = np.where(d[i] <= 1.3)[0]
        assert cnt[i] == len(expect)
        np.testing.assert_array_equal(np.sort(idx[i, : cnt[i]]), expect)
        assert np.all(idx[i, cnt[i] :] == -1)


def test_radius_neighbours_capped_random_subset_is_seeded():
    rng = np.random.default_rng(4)
    p = rng.uniform(-1, 1, size=(5000, 3))
    q = np.zeros((3, 3))
    a, ca = radius_neighbours(p, q, 1.0, max_nn=100, seed=7)
    b, cb = radius_neighbours(p, q, 1.0, max_nn=100, seed=7)
    c, _ = radius_neighbours(p, q, 1.0, max_nn=100, seed=8)
    np.testing.assert_array_equal(a, b)
    assert (ca == 100).all()
    assert not np.array_equal(a, c)
    assert np.all(np.linalg.norm(p[a[0]], axis=1) <= 1.0)
    # the subset is spread over the ball, not the nearest 100
    assert np.linalg.norm(p[a[0]], axis=1).max() > 0.8


def test_radius_neighbours_grouped_queries_match_one_query_at_a_time():
    # queries are searched in groups of one cell; each must get what it gets alone (its own
    # seeded subset via index_offset), for capped and uncapped lists, queries sharing cells,
    # far outside the points, and the uncapped lists in the same order
    rng = np.random.default_rng(6)
    p = rng.uniform(-2, 2, size=(4000, 3))
    q = np.concatenate([rng.uniform(-2.5, 2.5, size=(300, 3)), np.full((20, 3), 0.1) + rng.normal(0, 0.01, (20, 3)),
                        rng.uniform(20, 30, size=(5, 3))])
    for max_nn in (10_000, 20):
        idx, cnt = radius_neighbours(p, q, 0.5, max_nn=max_nn, seed=11)
        for i in range(len(q)):
            one, c1 = radius_neighbours(p, q[i:i + 1], 0.5, max_nn=max_nn, seed=11, index_offset=i)
            assert cnt[i] == c1[0]
            np.testing.assert_array_equal(idx[i], one[0])
        assert (cnt[-5:] == 0).all() and (cnt[:300] > 0).any()
        if max_nn == 20:
            assert (cnt == 20).sum() > 100  # the cap was exercised
    # the capped subset is the max_nn smallest hash(seed, query, point): the rule itself
    from umereg.geometry import _mix64

    idx, cnt = radius_neighbours(p, q[:50], 0.5, max_nn=20, seed=11)
    capped = 0
    for i in range(50):
        inside = np.flatnonzero(np.linalg.norm(p - q[i], axis=1) <= 0.5)
        if len(inside) <= 20:
            continue
        capped += 1
        with np.errstate(over="ignore"):  # the seed's multiply wraps around, as in the kernel
            base = _mix64(np.uint64(11) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(i))
        h = np.array([_mix64(base ^ np.uint64(j)) for j in inside], dtype=np.uint64)
        np.testing.assert_array_equal(np.sort(idx[i, :20]), np.sort(inside[np.argsort(h, kind="stable")[:20]]))
    assert capped > 10


def test_radius_neighbours_rows_searched_alone_get_the_whole_searchs_subsets():
    # an array index_offset: some rows of a query set, searched alone, get the same (capped,
    # seeded) neighbours as in the search of all of them; what the geometric coloring's
    # features at a subset of points rely on
    rng = np.random.default_rng(8)
    p = rng.uniform(-2, 2, size=(4000, 3))
    q = rng.uniform(-2, 2, size=(400, 3))
    idx, cnt = radius_neighbours(p, q, 0.6, max_nn=25, seed=3)
    assert (cnt == 25).sum() > 100
    rows = rng.choice(len(q), 60, replace=False)
    sub, csub = radius_neighbours(p, q[rows], 0.6, max_nn=25, seed=3, index_offset=rows)
    np.testing.assert_array_equal(sub, idx[rows])
    np.testing.assert_array_equal(csub, cnt[rows])
    plain, _ = radius_neighbours(p, q[rows], 0.6, max_nn=25, seed=3)
    assert not np.array_equal(plain, idx[rows])  # without the ids the subsets are drawn as rows 0..59
    with pytest.raises(ValueError, match="ids for"):
        radius_neighbours(p, q[rows], 0.6, max_nn=25, seed=3, index_offset=rows[:5])


def test_geometric_coloring_at_some_points_equals_those_rows():
    from umereg.coloring import GeometricColoring

    rng = np.random.default_rng(9)
    u, v = rng.uniform(0, 3, (2, 6000))
    p = np.stack([u, v, 0.2 * np.sin(2 * u) + 0.01 * rng.normal(size=u.size)], axis=1)
    col = GeometricColoring((0.1, 0.25, 0.5), seed=4)
    full = col(p)
    at = rng.choice(len(p), 500, replace=False)
    np.testing.assert_array_equal(col(p, at=at), full[at])


def test_kdtree_knn():
    rng = np.random.default_rng(5)
    p = rng.normal(size=(500, 3))
    d, i = KDTree(p).knn(p[:10], 3)
    assert (i[:, 0] == np.arange(10)).all() and np.allclose(d[:, 0], 0)
    brute = np.sort(np.linalg.norm(p[:10, None] - p[None], axis=2), axis=1)[:, :3]
    np.testing.assert_allclose(d, brute, atol=1e-9)


def _voxel_downsample_reference(points, voxel_size, seed=None):
    # the np.unique formulation voxel_downsample replaced (same keys, first point per voxel)
    n = len(points)
    order = np.arange(n) if seed is None else np.random.default_rng(seed).permutation(n)
    keys = np.floor(np.asarray(points, dtype=np.float64)[order] / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    _, first = np.unique((keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2], return_index=True)
    return order[first]


def test_voxel_downsample_hash_pass_matches_the_sort_formulation():
    rng = np.random.default_rng(7)
    clouds = [rng.normal(size=(200_000, 3)) * 20.0,  # ~all points distinct voxels at 0.05: the hash grows
              rng.uniform(-5, 5, (50_000, 3)).astype(np.float32) + np.float32(1000.0),
              rng.normal(size=(30_000, 3)) + [4.5e5, 5.5e6, 100.0]]
    for p in clouds:
        for vs in (0.05, 0.3, 2.0):
            for seed in (None, 11):
                out, idx = voxel_downsample(p, vs, seed=seed)
                np.testing.assert_array_equal(idx, _voxel_downsample_reference(p, vs, seed))
                np.testing.assert_array_equal(out, p[idx])
