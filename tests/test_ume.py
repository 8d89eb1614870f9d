"""Properties of UME descriptors and the Grassmann distance that must hold exactly."""

import numpy as np
import pytest

from umereg.coloring.oracle import OracleColoring
from umereg.geometry import make_T, random_rotation, transform_points
from umereg.ume.descriptors import full_rank_mask, local_ume, ume_from_neighbourhoods
from umereg.ume.distance import dpf, dpf_matrix, dpf_nearest, grassmann_bases, projection_vectors


def _cloud(rng, n=4000):
    return rng.uniform(-10, 10, size=(n, 3))


def test_ume_covariance_under_rigid_motion():
    """Same points, invariant features: H' = H D with D = [[1, t^T], [0, R^T]] (absolute coords)."""
    rng = np.random.default_rng(0)
    p = _cloud(rng, 500)
    f = OracleColoring(np.eye(4), seed=1)(p).astype(np.float64)
    R = random_rotation(rng)
    t = rng.normal(size=3) * 20
    q = transform_points(make_T(R, t), p)
    idx = np.arange(len(p))[None, :]
    cnt = np.array([len(p)])
    zero = np.zeros((1, 3))
    H = ume_from_neighbourhoods(p, f, zero, idx, cnt)[0]
    H2 = ume_from_neighbourhoods(q, f, zero, idx, cnt)[0]
    D = np.zeros((4, 4))
    D[0, 0] = 1
    D[0, 1:] = t
    D[1:, 1:] = R.T
    np.testing.assert_allclose(H2, H @ D, atol=1e-9, rtol=0)
    # the column space is invariant: d_pF = 0
    Q1, Q2 = grassmann_bases(np.stack([H, H2]))
    assert dpf(Q1, Q2) < 1e-6


def test_local_ume_keypoint_centred_covariance():
    """Keypoint-centred descriptors of corresponding keypoints satisfy H' = H diag(1, R^T)."""
    rng = np.random.default_rng(1)
    p = _cloud(rng)
    f = OracleColoring(np.eye(4), seed=2)(p)
    T = make_T(random_rotation(rng), rng.normal(size=3) * 50)
    q = transform_points(T, p)
    kp = p[:50]
    H, ok = local_ume(p, f, kp, radius=4.0, max_nn=10_000, seed=0)
    H2, ok2 = local_ume(q, f, transform_points(T, kp), radius=4.0, max_nn=10_000, seed=0)
    assert ok.all() and ok2.all()
    D = np.eye(4)
    D[1:, 1:] = T[:3, :3].T
    np.testing.assert_allclose(H2, H @ D, atol=1e-9)


def test_dpf_symmetric_in_range_and_scale_invariant():
    rng = np.random.default_rng(2)
    H = rng.normal(size=(40, 32, 4))
    Q = grassmann_bases(H)
    v = projection_vectors(Q, dtype=np.float64)
    D = dpf_matrix(v, v)
    np.testing.assert_allclose(D, D.T, atol=1e-9)
    assert D.min() >= 0 and D.max() <= 2
    np.testing.assert_allclose(np.diag(D), 0, atol=1e-6)
    # the GEMM form equals the definition ||P_X - P_Y||_F / sqrt 2
    P = np.einsum("kia,kja->kij", Q, Q)
    direct = np.linalg.norm(P[:, None] - P[None], axis=(2, 3)) / np.sqrt(2)
    np.testing.assert_allclose(D, direct, atol=1e-6)
    # per-descriptor positive (and negative) scale does not change anything
    scale = rng.uniform(0.01, 100, size=40) * rng.choice([-1, 1], size=40)
    v2 = projection_vectors(grassmann_bases(H * scale[:, None, None]), dtype=np.float64)
    np.testing.assert_allclose(dpf_matrix(v2, v), D, atol=1e-6)
    # orthogonal subspaces are at the maximum distance 2
    E = np.zeros((2, 32, 4))
    E[0, :4] = np.eye(4)
    E[1, 4:8] = np.eye(4)
    assert abs(dpf(*grassmann_bases(E)) - 2.0) < 1e-9


@pytest.mark.filterwarnings("ignore:precision bf16 on a CPU without native bf16")
def test_dpf_nearest_matches_full_matrix():
    rng = np.random.default_rng(3)
    vs = projection_vectors(grassmann_bases(rng.normal(size=(300, 32, 4))))
    vt = projection_vectors(grassmann_bases(rng.normal(size=(257, 32, 4))))
    D = dpf_matrix(vs, vt)
    ra, rd, ca, cd = dpf_nearest(vs, vt, chunk_size=64)
    np.testing.assert_array_equal(ra, D.argmin(axis=1))
    np.testing.assert_array_equal(ca, D.argmin(axis=0))
    np.testing.assert_allclose(rd, D.min(axis=1), atol=1e-5)
    np.testing.assert_allclose(cd, D.min(axis=0), atol=1e-5)
    # rows only (nearest-neighbour softmax matching): the same rows, no column side
    for precision in ("fp32", "bf16"):
        ra2, rd2, ca2, cd2 = dpf_nearest(vs, vt, chunk_size=64, precision=precision, columns=False)
        assert len(ca2) == len(cd2) == 0
        assert np.mean(ra2 == ra) >= (1.0 if precision == "fp32" else 0.99)
        np.testing.assert_allclose(rd2, D[np.arange(len(ra2)), ra2], atol=1e-4)


def test_projection_vectors_give_the_squared_frobenius_overlap():
    rng = np.random.default_rng(8)
    Q1 = grassmann_bases(rng.normal(size=(20, 32, 4)))
    Q2 = grassmann_bases(rng.normal(size=(20, 32, 4)))
    v1, v2 = projection_vectors(Q1, np.float64), projection_vectors(Q2, np.float64)
    direct = np.sum(np.einsum("kia,kib->kab", Q1, Q2) ** 2, axis=(1, 2))
    np.testing.assert_allclose(np.sum(v1 * v2, axis=1), direct, atol=1e-12)
    np.testing.assert_allclose(np.sum(v1 * v1, axis=1), 4.0, atol=1e-12)  # ||P||_F^2 = rank


@pytest.mark.filterwarnings("ignore:precision bf16 on a CPU without native bf16")
def test_bf16_shortlist_with_exact_rerank_finds_the_fp32_neighbours():
    rng = np.random.default_rng(5)
    Ht = rng.normal(size=(400, 32, 4))
    Hs = Ht[rng.permutation(400)[:300]] + 0.05 * rng.normal(size=(300, 32, 4))  # noisy copies
    vs = projection_vectors(grassmann_bases(Hs))
    vt = projection_vectors(grassmann_bases(Ht))
    D = dpf_matrix(vs, vt)
    ra, rd, ca, cd = dpf_nearest(vs, vt, chunk_size=64, precision="bf16")
    assert np.mean(ra == D.argmin(axis=1)) >= 0.99
    # the returned distances are the exact (fp32) ones of the returned neighbours
    np.testing.assert_allclose(rd, D[np.arange(len(ra)), ra], atol=1e-4)
    np.testing.assert_allclose(cd, D[ca, np.arange(len(ca))], atol=1e-4)


def test_rank_deficient_descriptors_are_flagged():
    rng = np.random.default_rng(4)
    H = rng.normal(size=(3, 32, 4))
    H[1, :, 3] = H[1, :, 2] * 2.0  # rank 3
    H[2] = 0.0
    assert full_rank_mask(H).tolist() == [True, False, False]
    # constant features on a neighbourhood give rank 1: flagged invalid
    p = rng.uniform(-1, 1, size=(200, 3))
    _, ok = local_ume(p, np.ones((200, 32), np.float32), p[:5], radius=3.0, max_nn=500)
    assert not ok.any()


def test_local_ume_rejects_mismatched_features():
    with pytest.raises(ValueError):
        local_ume(np.zeros((10, 3)), np.zeros((9, 32)), np.zeros((1, 3)), radius=1, max_nn=5)
