"""The ``object`` preset on the real Stanford bunny scans (bun045 -> bun000, 45 deg apart),
as given and under large random rotations of the source (issue: indoor / objects)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import umereg
from umereg.io import read_points
from umereg.geometry import transform_points
from umereg.metrics import registration_errors, rmse_under


def _register_rotated(src, tgt, seed, preset):
    """Register ``src`` turned by a random rotation (seeded; none for ``seed`` None): the
    result and the 4x4 rotation."""
    from scipy.spatial.transform import Rotation

    R = np.eye(4)
    if seed is not None:
        R[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no learned weights ship for these presets: geometric coloring
        res = umereg.register(src[:, :3] @ R[:3, :3].T, tgt, preset=preset)
    return res, R


@pytest.mark.parametrize("seed", [None, 1, 5, 7])  # 7: 154 deg, 5: 168 deg
def test_bunny_object_preset_under_large_rotations(shared_data, seed):
    root = shared_data / "bunny"
    tok = next(ln.split() for ln in (root / "pairs.txt").read_text().splitlines() if not ln.startswith("#"))
    T = np.array(tok[2:18], dtype=np.float64).reshape(4, 4)
    src, tgt = read_points(root / tok[0]), read_points(root / tok[1])
    res, R = _register_rotated(src, tgt, seed, "object")
    rre, rte = registration_errors(res.T_target_source, T @ np.linalg.inv(R))
    # a 15 cm object: 3 deg and 5 mm (the list's own ground truth is good to about 1 deg)
    assert rre <= 3.0 and rte <= 0.005, (rre, rte)


def _3dmatch_pairs(shared_data):
    root = shared_data / "3dmatch"
    if not (root / "pairs.txt").is_file():
        pytest.skip("no 3DMatch fragments in ../shared/data")
    rows = [ln.split() for ln in (root / "pairs.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    return root, rows


@pytest.mark.parametrize("seed", [None, 3])
@pytest.mark.parametrize("index", [0, 1])
def test_real_3dmatch_pairs_register_as_given_and_under_random_rotations(shared_data, index, seed):
    """The real 3DMatch fragments of ../shared/data (indoor preset): registered at the
    benchmark's criterion (RMSE under the ground truth < 0.2 m), as given and with the
    source under a random SO(3) rotation."""
    root, rows = _3dmatch_pairs(shared_data)
    tok = rows[index]
    T = np.array(tok[6:22], dtype=np.float64).reshape(4, 4)
    src, tgt = read_points(root / tok[0])[:, :3], read_points(root / tok[1])[:, :3]
    res, R = _register_rotated(src, tgt, seed, "indoor")
    p = (src @ R[:3, :3].T)[:: max(1, len(src) // 5000)]
    rmse = rmse_under(res.T_target_source, p, transform_points(T @ np.linalg.inv(R), p))
    assert rmse < 0.2, rmse


def test_indoor_benchmark_reports_inlier_ratio_and_feature_match_recall(shared_data, tmp_path):
    """``umereg bench`` on the real 3DMatch pairs with the indoor preset: the umereg method
    reports its d_pF matches, so each pair gets an inlier ratio (matches within 10 cm under
    the ground truth) and the run a feature-match recall (pairs with IR > 5 %)."""
    from umereg.benchmarks.runner import load_results, open_benchmark, run_benchmark

    root, _ = _3dmatch_pairs(shared_data)
    pairs = open_benchmark("3dmatch", str(root / "pairs.txt"), root).head(1)
    s = run_benchmark(pairs, "umereg", tmp_path / "run", {"preset": "indoor", "coloring": "geometric"},
                      dataset_kind="3dmatch", progress=False, plots=False)
    rec = load_results(tmp_path / "run")[0]
    assert rec["n_correspondences"] == rec["extras"]["n_hypotheses"]  # one match per hypothesis
    # some matches are right (the geometric coloring: ~3 % of them on pair 5 -> 0); one right match suffices
    assert 0.0 < rec["inlier_ratio"] <= 1.0 and rec["rmse_m"] < 0.2
    assert s["inlier_ratio"] == rec["inlier_ratio"] and s["rr_rmse"] == 1.0
    assert s["feature_match_recall"] == float(rec["inlier_ratio"] > 0.05)
    off = run_benchmark(pairs, "umereg", tmp_path / "off", {"preset": "indoor", "coloring": "geometric",
                                                              "overrides": {"inlier_ratio": False}},
                        dataset_kind="3dmatch", progress=False, plots=False)
    assert "inlier_ratio" not in off and "feature_match_recall" not in off
