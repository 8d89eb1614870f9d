"""Benchmark pairs with a randomly turned source (``umereg.datasets.rotations``, ``umereg bench --rotations``)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from umereg.benchmarks.methods import METHODS, register_method
from umereg.benchmarks.runner import run_benchmark
from umereg.datasets import Pair, PairList, PointsFile, write_pair_list
from umereg.datasets.rotations import RotatedCloud, trial_rotation, with_source_rotations
from umereg.errors import InputError
from umereg.geometry import make_T, rotation_angle_deg, rotation_z, transform_points


def _pairs(tmp_path: Path | None = None) -> PairList:
    rng = np.random.default_rng(3)
    src = rng.uniform(-5, 5, (300, 3))
    Ts = [np.eye(4), make_T(rotation_z(25.0), [1.0, -2.0, 0.5])]
    pairs = []
    for k, T in enumerate(Ts):
        if tmp_path is None:
            pairs.append(Pair(src, transform_points(T, src), T, {"id": f"p{k}"}))
        else:  # file-backed, as every list loader makes them
            np.save(tmp_path / f"s{k}.npy", src)
            np.save(tmp_path / f"t{k}.npy", transform_points(T, src))
            pairs.append(Pair(PointsFile.of(tmp_path / f"s{k}.npy"), PointsFile.of(tmp_path / f"t{k}.npy"), T,
                              {"id": f"p{k}"}))
    return PairList("toy", pairs)


def kabsch_method(source, target, options):
    """Stand-in that knows the correspondences (the toy clouds share their point order): exact."""
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    U, _, Vt = np.linalg.svd((source - cs).T @ (target - ct))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_T(R, ct - R @ cs), {}


@pytest.mark.parametrize("file_backed", [False, True])
def test_turned_source_keeps_the_ground_truth_exact(tmp_path, file_backed):
    base = _pairs(tmp_path if file_backed else None)
    rot = with_source_rotations(base, 3)
    assert len(rot) == 8 and rot.name == "toy+rot3"
    assert [p.id for p in rot][:4] == ["p0", "p0/rot1", "p0/rot2", "p0/rot3"]
    assert [p.metadata["index"] for p in rot] == list(range(8))
    for p in rot:
        orig = base[int(p.id[1])]
        src, tgt = p.load()
        # the turned source under the new ground truth lands exactly where the original did
        np.testing.assert_allclose(transform_points(p.T_target_source, src),
                                   transform_points(orig.T_target_source, orig.load_source()), atol=1e-9)
        np.testing.assert_array_equal(tgt, orig.load_target())
        np.testing.assert_allclose(p.T_target_source[:3, 3], orig.T_target_source[:3, 3])  # about the origin
        trial = p.metadata["rotation_trial"]
        assert (trial == 0) == (p.metadata["source_rotation_deg"] == 0.0)
        assert p.metadata["rotation_deg"] == pytest.approx(float(rotation_angle_deg(p.T_target_source[:3, :3])))
        if file_backed:
            assert isinstance(p.source, PointsFile)  # still one lazy read
    pickle.loads(pickle.dumps(rot[1].source))  # lazy clouds go to worker processes


def test_rotations_are_seeded_per_pair_and_trial():
    a = with_source_rotations(_pairs(), 2)
    b = with_source_rotations(_pairs().head(1), 2)  # a subset turns its pairs the same way
    np.testing.assert_array_equal(a[1].T_target_source, b[1].T_target_source)
    np.testing.assert_array_equal(trial_rotation("p0", 1), trial_rotation("p0", 1))
    assert not np.allclose(trial_rotation("p0", 1), trial_rotation("p0", 2))
    assert not np.allclose(trial_rotation("p0", 1), trial_rotation("p1", 1))
    assert not np.allclose(trial_rotation("p0", 1), trial_rotation("p0", 1, seed=1))
    # uniform on SO(3): the angle's mean is pi/2 + 2/pi rad = 126.5 deg (sd of the mean over 400 ~2.1 deg)
    angles = [float(rotation_angle_deg(trial_rotation("x", k))) for k in range(1, 401)]
    assert 119.0 < np.mean(angles) < 134.0 and max(angles) > 170.0
    for k in (1, 2, 3):
        assert float(rotation_angle_deg(trial_rotation("x", k, angle_deg=90.0))) == pytest.approx(90.0)
    Q = trial_rotation("x", 1)
    np.testing.assert_allclose(Q @ Q.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Q) == pytest.approx(1.0)
    cloud = RotatedCloud(np.eye(3), tuple(map(tuple, Q)))
    np.testing.assert_allclose(cloud(), np.eye(3) @ Q.T, atol=1e-12)


def test_bad_rotation_arguments():
    with pytest.raises(InputError, match=">= 0"):
        with_source_rotations(_pairs(), -1)
    with pytest.raises(InputError, match="180"):
        with_source_rotations(_pairs(), 2, angle_deg=200.0)
    assert with_source_rotations(_pairs(), 0).name == "toy"


def test_runner_reports_as_given_and_rotated(tmp_path):
    register_method("test-kabsch", kabsch_method)
    try:
        pairs = with_source_rotations(_pairs(), 2)
        exact = run_benchmark(pairs, "test-kabsch", tmp_path / "k", progress=False, plots=False)
        ident = run_benchmark(pairs, "identity", tmp_path / "i", progress=False, plots=False)
    finally:
        del METHODS["test-kabsch"]
    assert exact["by_source_rotation"]["as_given"]["n_pairs"] == 2
    assert exact["by_source_rotation"]["rotated"]["n_pairs"] == 4
    assert exact["rr_strict"] == 1.0 and exact["by_source_rotation"]["rotated"]["rr_strict"] == 1.0
    # the identity is right only for the untouched identity pair
    assert ident["by_source_rotation"]["as_given"]["rr_normal"] == 0.5
    assert ident["by_source_rotation"]["rotated"]["rr_normal"] == 0.0
    assert json.loads((tmp_path / "k" / "config.json").read_text())["dataset"]["rotations"]["n"] == 2


def test_bench_cli_rotations(tmp_path):
    from typer.testing import CliRunner

    from umereg.cli import app

    base = _pairs(tmp_path)
    rows = [(p.source.path, p.target.path, p.T_target_source) for p in base]
    write_pair_list(tmp_path / "list.txt", rows)
    runner = CliRunner()
    out = tmp_path / "run"
    res = runner.invoke(app, ["bench", "--dataset", "pairs", "--benchmark", str(tmp_path / "list.txt"),
                              "--method", "identity", "--rotations", "2", "--out", str(out), "--quiet", "--no-plots"])
    assert res.exit_code == 0, res.output
    assert "source rotated" in res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_pairs"] == 6 and summary["by_source_rotation"]["rotated"]["n_pairs"] == 4
    res = runner.invoke(app, ["bench", "--dataset", "pairs", "--benchmark", str(tmp_path / "list.txt"),
                              "--method", "identity", "--rotation-deg", "30", "--out", str(tmp_path / "r2")])
    assert res.exit_code == 2 and "--rotations" in res.output
