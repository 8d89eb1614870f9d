"""Tests of umereg.posegraph: file formats, information model, optimisation, validation."""

from __future__ import annotations

import csv
import math
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from umereg.errors import InputError
from umereg.posegraph import (
    Edge,
    information_from_quality,
    odometry_edges,
    optimize_pose_graph,
    read_g2o,
    read_kitti_poses,
    read_tum_poses,
    write_edges_csv,
    write_g2o,
    write_kitti_poses,
    write_tum_poses,
)


def _pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([_pose(rng.normal(size=3), rng.normal(scale=50.0, size=3)) for _ in range(n)])


def _known_information() -> np.ndarray:
    """Symmetric positive-definite 6x6 with distinct, recognisable entries."""
    M = np.diag([100.0, 200.0, 300.0, 4000.0, 5000.0, 6000.0])
    for r in range(6):
        for c in range(r + 1, 6):
            M[r, c] = M[c, r] = (r + 1) + (c + 1) / 10.0  # e.g. M[0,1] = 1.2, M[3,5] = 4.6
    np.linalg.cholesky(M)
    return M


def _square_loop(n_per_side: int = 10, side_m: float = 20.0, yaw_bias_deg: float = 0.0) -> np.ndarray:
    """Poses around a square (4 * n_per_side of them), optionally with a yaw bias per step."""
    step = side_m / n_per_side
    poses = [np.eye(4)]
    for k in range(4 * n_per_side - 1):
        yaw = (math.pi / 2 if (k + 1) % n_per_side == 0 else 0.0) + math.radians(yaw_bias_deg)
        poses.append(poses[-1] @ _pose((0.0, 0.0, yaw), (step, 0.0, 0.0)))
    return np.stack(poses)


# ---------------------------------------------------------------------------------- g2o


def test_g2o_round_trip_poses_and_edges(tmp_path):
    poses = _random_poses(5)
    info = _known_information()
    edges = odometry_edges(poses) + [Edge(0, 3, np.linalg.inv(poses[0]) @ poses[3], info, kind="loop")]
    path = tmp_path / "graph.g2o"
    write_g2o(path, poses, edges)
    read_poses, read_edges = read_g2o(path)
    assert sorted(read_poses) == list(range(5))
    for k in range(5):
        np.testing.assert_allclose(read_poses[k], poses[k], atol=1e-8, rtol=0)
    assert len(read_edges) == len(edges)
    for a, b in zip(edges, read_edges):
        assert (a.i, a.j, a.kind) == (b.i, b.j, b.kind)
        np.testing.assert_allclose(b.T_i_j, a.T_i_j, atol=1e-8, rtol=0)
        np.testing.assert_array_equal(b.information, a.information)
    # writing what was read gives the same file, up to the last bit of a quaternion
    path2 = tmp_path / "graph2.g2o"
    write_g2o(path2, read_poses, read_edges)
    lines1, lines2 = path.read_text().splitlines(), path2.read_text().splitlines()
    assert len(lines1) == len(lines2)
    for l1, l2 in zip(lines1, lines2):
        t1, t2 = l1.split(), l2.split()
        assert t1[:3] == t2[:3] and len(t1) == len(t2)
        np.testing.assert_allclose([float(v) for v in t1[3:]], [float(v) for v in t2[3:]], rtol=1e-13, atol=1e-14)


def test_g2o_line_layout_and_information_order(tmp_path):
    T = _pose((0.1, -0.2, 0.3), (1.5, -2.25, 3.0))
    info = _known_information()
    path = tmp_path / "g.g2o"
    write_g2o(path, np.stack([np.eye(4), T]), [Edge(0, 1, T, info)], fix_first=True)
    lines = path.read_text().splitlines()
    assert lines[0].split()[:2] == ["VERTEX_SE3:QUAT", "0"]
    assert lines[1].split()[:2] == ["VERTEX_SE3:QUAT", "1"]
    assert lines[2] == "FIX 0"
    tok = lines[3].split()
    assert tok[:3] == ["EDGE_SE3:QUAT", "0", "1"] and len(tok) == 31
    assert [float(v) for v in tok[3:6]] == [1.5, -2.25, 3.0]
    q = np.array([float(v) for v in tok[6:10]])
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], atol=1e-12)
    entries = [float(v) for v in tok[10:]]
    expected = [info[r, c] for r in range(6) for c in range(r, 6)]  # upper triangle, row-major
    assert entries == expected
    # translation block first: I11 = 100 (x), I44 = 4000 (rotation about x) at index 15
    assert entries[0] == 100.0 and entries[1] == 1.2 and entries[15] == 4000.0 and entries[20] == 6000.0


def test_g2o_quaternion_sign_convention(tmp_path):
    # scipy gives w < 0 for this one; also a rotation by ~pi
    R1 = Rotation.from_quat([0.3, -0.5, 0.4, -0.7]).as_matrix()
    R2 = Rotation.from_rotvec([0.0, 0.0, math.pi - 1e-9]).as_matrix()
    poses = np.stack([np.eye(4), np.eye(4), np.eye(4)])
    poses[1, :3, :3] = R1
    poses[2, :3, :3] = R2
    path = tmp_path / "q.g2o"
    write_g2o(path, poses, [], fix_first=False)
    for line, R in zip(path.read_text().splitlines(), (np.eye(3), R1, R2)):
        q = np.array([float(v) for v in line.split()[5:9]])
        assert q[3] >= 0.0
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)
    assert line.split()[8] != "-0.0"


def test_g2o_without_poses_and_from_mapping(tmp_path):
    T = _pose((0.0, 0.0, 0.2), (1.0, 0.0, 0.0))
    path = tmp_path / "edges_only.g2o"
    write_g2o(path, None, [Edge(3, 7, T, np.eye(6))])
    text = path.read_text()
    assert "VERTEX" not in text and "FIX" not in text
    poses, edges = read_g2o(path)
    assert poses == {} and [(e.i, e.j, e.kind) for e in edges] == [(3, 7, "loop")]
    # mapping with sparse ids; FIX names the lowest id
    path2 = tmp_path / "sparse.g2o"
    write_g2o(path2, {7: T, 3: np.eye(4)}, edges)
    assert "FIX 3" in path2.read_text().splitlines()
    with pytest.raises(InputError, match="vertex 7 is unknown"):
        write_g2o(path2, {3: np.eye(4)}, edges)


def _edge_line(i: int = 0, j: int = 1, diag: tuple[float, ...] = (1.0,) * 6) -> str:
    info = [str(diag[r]) if r == c else "0" for r in range(6) for c in range(r, 6)]
    return f"EDGE_SE3:QUAT {i} {j} 1 0 0 0 0 0 1 " + " ".join(info)


def test_read_g2o_malformed_lines(tmp_path):
    good_v = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1"
    cases = {
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 1": r":2: VERTEX_SE3:QUAT needs 8 values",
        "VERTEX_SE3:QUAT 1 0 0 x 0 0 0 1": r":2: 'x' is not a number",
        "VERTEX_SE3:QUAT 1 0 0 0 0 0 0 0": r":2: quaternion has zero length",
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1": r":2: vertex 0 is defined twice",
        "VERTEX_SE3:QUAT a 0 0 0 0 0 0 1": r":2: vertex id 'a' is not an integer",
        "VERTEX_SE2 1 0 0 0": r":2: unsupported record 'VERTEX_SE2'",
        _edge_line().rsplit(" ", 1)[0]: r":2: EDGE_SE3:QUAT needs 30 values",
        _edge_line(0, 0): r":2: edge 0->0: an edge must join two different vertices",
        _edge_line(diag=(1, 1, 1, 1, 1, -1)): r":2: edge 0->1: information matrix is not positive definite",
        "VERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n" + _edge_line(0, 5): r":3: edge 0->5: vertex 5 is unknown",
    }
    for k, (line, pattern) in enumerate(cases.items()):
        path = tmp_path / f"bad{k}.g2o"
        path.write_text(f"{good_v}\n{line}\n")
        with pytest.raises(InputError, match=pattern) as exc:
            read_g2o(path)
        assert str(exc.value).startswith(f"{path}:")
    # comments, blank lines and FIX are accepted
    path = tmp_path / "ok.g2o"
    path.write_text(f"# a comment\n\n{good_v}\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 2\nFIX 0\n{_edge_line()}  # trailing\n")
    poses, edges = read_g2o(path)
    assert sorted(poses) == [0, 1] and len(edges) == 1 and edges[0].kind == "odometry"
    with pytest.raises(InputError, match="file not found"):
        read_g2o(tmp_path / "missing.g2o")


# ---------------------------------------------------------------------------------- CSV


def test_write_edges_csv(tmp_path):
    T = _pose((0.0, 0.0, 0.3), (1.0, 2.0, 3.0))
    edges = [
        Edge(0, 1, T, np.eye(6), kind="odometry"),
        Edge(0, 5, T, np.eye(6), kind="loop", metadata={"rmse_m": 0.03}),
    ]
    path = tmp_path / "edges.csv"
    write_edges_csv(path, edges, extra_columns=[{"verdict": "odometry"}, {"p_correct": 0.875, "verdict": "accepted"}])
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["i", "j", "kind", "x", "y", "z", "qx", "qy", "qz", "qw", "verdict", "rmse_m", "p_correct"]
    assert rows[0]["verdict"] == "odometry" and rows[0]["rmse_m"] == "" and rows[0]["p_correct"] == ""
    assert rows[1]["i"] == "0" and rows[1]["j"] == "5" and rows[1]["kind"] == "loop"
    assert float(rows[1]["rmse_m"]) == 0.03 and float(rows[1]["p_correct"]) == 0.875
    q = [float(rows[1][k]) for k in ("qx", "qy", "qz", "qw")]
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], atol=1e-12)
    assert [float(rows[1][k]) for k in "xyz"] == [1.0, 2.0, 3.0]
    with pytest.raises(InputError, match="rows for 2 edges"):
        write_edges_csv(path, edges, extra_columns=[{}])
    with pytest.raises(InputError, match="clashes"):
        write_edges_csv(path, edges, extra_columns=[{"x": 1}, {}])


# ---------------------------------------------------------------------------------- trajectories


def test_kitti_round_trip(tmp_path):
    poses = _random_poses(6, seed=1)
    path = tmp_path / "traj.txt"
    write_kitti_poses(path, poses)
    lines = path.read_text().splitlines()
    assert len(lines) == 6 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(read_kitti_poses(path), poses, atol=1e-8, rtol=0)


def test_tum_round_trip(tmp_path):
    poses = _random_poses(4, seed=2)
    path = tmp_path / "traj.tum"
    write_tum_poses(path, poses)
    t, back = read_tum_poses(path)
    np.testing.assert_array_equal(t, [0.0, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(back, poses, atol=1e-8, rtol=0)
    for line in path.read_text().splitlines():
        assert len(line.split()) == 8 and float(line.split()[7]) >= 0.0
    stamps = [1700000000.123456, 1700000000.223456, 1700000000.323456, 1700000000.5]
    write_tum_poses(path, poses, timestamps=stamps)
    t, _ = read_tum_poses(path)
    np.testing.assert_array_equal(t, stamps)
    with pytest.raises(InputError, match="expected 4 values"):
        write_tum_poses(path, poses, timestamps=[0.0, 1.0])


# ---------------------------------------------------------------------------------- information


def test_information_from_quality_model_and_monotonicity():
    info = information_from_quality(0.05, 1.0)
    np.testing.assert_allclose(np.diag(info), [400.0] * 3 + [40000.0] * 3)
    assert np.count_nonzero(info - np.diag(np.diag(info))) == 0
    # floors and defaults
    np.testing.assert_allclose(np.diag(information_from_quality(0.0, None)), [2500.0] * 3 + [250000.0] * 3)
    np.testing.assert_allclose(np.diag(information_from_quality(None, None)), [100.0] * 3 + [10000.0] * 3)
    np.testing.assert_allclose(np.diag(information_from_quality(0.001, 1.0, min_sigma_t=0.001))[3:], [1 / 0.002**2] * 3)
    # monotone: more rmse -> less information; more p_correct -> more information
    rmses = [0.0, 0.01, 0.02, 0.05, 0.1, 0.5, 2.0]
    d = [np.diag(information_from_quality(r, 0.9)) for r in rmses]
    assert all(np.all(a >= b) for a, b in zip(d, d[1:]))
    assert np.all(d[0] > d[-1])
    ps = [-1.0, 0.0, 1e-4, 0.01, 0.3, 0.9, 1.0, 5.0]
    d = [np.diag(information_from_quality(0.05, p)) for p in ps]
    assert all(np.all(a <= b) for a, b in zip(d, d[1:]))
    np.testing.assert_allclose(d[0], d[2])  # clipped at 1e-3
    np.testing.assert_allclose(d[-1], d[-2])  # clipped at 1
    np.testing.assert_allclose(d[0], 1e-3 * d[-1])
    for bad in [(float("nan"), 1.0), (-0.1, 1.0), (0.1, float("inf"))]:
        with pytest.raises(InputError):
            information_from_quality(*bad)


def test_odometry_edges():
    poses = _random_poses(4, seed=3)
    edges = odometry_edges(poses, sigma_t=0.1, sigma_r_deg=1.0)
    assert [(e.i, e.j, e.kind) for e in edges] == [(0, 1, "odometry"), (1, 2, "odometry"), (2, 3, "odometry")]
    for e in edges:
        np.testing.assert_allclose(poses[e.i] @ e.T_i_j, poses[e.j], atol=1e-9)
    np.testing.assert_allclose(np.diag(edges[0].information), [100.0] * 3 + [1 / math.radians(1.0) ** 2] * 3)
    assert odometry_edges(poses[:1]) == []


# ---------------------------------------------------------------------------------- validation


def test_bad_input_raises_input_error(tmp_path):
    good = np.eye(4)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    not_rot = np.eye(4)
    not_rot[0, 0] = 2.0
    reflect = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(InputError, match="NaN or infinite"):
        Edge(0, 1, nan, np.eye(6))
    with pytest.raises(InputError, match="not a rotation"):
        Edge(0, 1, not_rot, np.eye(6))
    with pytest.raises(InputError, match="not a rotation"):
        Edge(0, 1, reflect, np.eye(6))
    with pytest.raises(InputError, match="4x4"):
        Edge(0, 1, np.eye(3), np.eye(6))
    with pytest.raises(InputError, match="6x6"):
        Edge(0, 1, good, np.eye(3))
    with pytest.raises(InputError, match="not symmetric"):
        Edge(0, 1, good, np.eye(6) + np.triu(np.ones((6, 6)), 1))
    with pytest.raises(InputError, match="positive definite"):
        Edge(0, 1, good, np.diag([1.0, 1, 1, 1, 1, 0]))
    with pytest.raises(InputError, match="kind"):
        Edge(0, 1, good, np.eye(6), kind="odom")
    with pytest.raises(InputError, match="different vertices"):
        Edge(2, 2, good, np.eye(6))
    with pytest.raises(InputError, match="non-negative integer"):
        Edge(-1, 2, good, np.eye(6))
    with pytest.raises(InputError, match=r"\(F,4,4\)"):
        write_kitti_poses(tmp_path / "k.txt", np.eye(4))
    with pytest.raises(InputError, match=r"poses\[1\]: contains NaN"):
        write_tum_poses(tmp_path / "t.txt", np.stack([good, nan]))
    with pytest.raises(InputError, match="vertex 2 is unknown"):
        write_g2o(tmp_path / "g.g2o", np.stack([good, good]), [Edge(0, 2, good, np.eye(6))])
    with pytest.raises(InputError, match="vertex 2 is unknown"):
        optimize_pose_graph(np.stack([good, good]), [Edge(0, 2, good, np.eye(6))])
    with pytest.raises(InputError, match="fixed: vertex 5"):
        optimize_pose_graph(np.stack([good, good]), [Edge(0, 1, good, np.eye(6))], fixed=(5,))
    with pytest.raises(InputError, match="Edge objects"):
        write_edges_csv(tmp_path / "e.csv", [(0, 1)])


def test_optimize_reports_missing_gtsam(monkeypatch):
    monkeypatch.setitem(sys.modules, "gtsam", None)  # makes `import gtsam` raise ImportError
    poses = _square_loop(2)
    with pytest.raises(InputError, match=r"needs gtsam: pip install 'umereg\[graph\]'"):
        optimize_pose_graph(poses, odometry_edges(poses))


# ---------------------------------------------------------------------------------- optimisation


def test_optimize_square_loop_removes_drift():
    pytest.importorskip("gtsam")
    truth = _square_loop(10, 20.0)
    drifted = _square_loop(10, 20.0, yaw_bias_deg=0.6)
    assert truth.shape == (40, 4, 4)
    np.testing.assert_allclose(truth[-1] @ _pose((0, 0, math.pi / 2), (2.0, 0, 0)), np.eye(4), atol=1e-9)
    edges = odometry_edges(drifted, sigma_t=0.05, sigma_r_deg=0.5)
    loop_info = np.diag([1e4] * 3 + [1e6] * 3)
    edges.append(Edge(39, 0, np.linalg.inv(truth[39]) @ truth[0], loop_info, kind="loop"))
    edges.append(Edge(0, 20, np.linalg.inv(truth[0]) @ truth[20], loop_info, kind="loop"))
    out = optimize_pose_graph(drifted, edges, fixed=(0,))
    assert out.shape == (40, 4, 4) and np.all(np.isfinite(out))
    np.testing.assert_array_equal(out[0], drifted[0])
    err_before = np.linalg.norm(drifted[-1, :3, 3] - truth[-1, :3, 3])
    err_after = np.linalg.norm(out[-1, :3, 3] - truth[-1, :3, 3])
    assert err_before > 3.0
    assert err_after < 0.2 * err_before
    mean_before = np.mean(np.linalg.norm(drifted[:, :3, 3] - truth[:, :3, 3], axis=1))
    mean_after = np.mean(np.linalg.norm(out[:, :3, 3] - truth[:, :3, 3], axis=1))
    assert mean_after < 0.3 * mean_before
    for T in out:  # proper rigid transforms
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_optimize_information_ordering_and_gauge():
    """Translation info must weigh translation, rotation info rotation (g2o -> GTSAM reorder)."""
    pytest.importorskip("gtsam")
    a = _pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))  # trusted for translation
    b = _pose((0.0, 0.0, 0.2), (2.0, 0.0, 0.0))  # trusted for rotation
    edges = [
        Edge(0, 1, a, np.diag([1e6] * 3 + [1.0] * 3)),
        Edge(0, 1, b, np.diag([1.0] * 3 + [1e6] * 3)),
    ]
    start = np.stack([np.eye(4), _pose((0, 0, 0.05), (1.4, 0.1, 0.0)), _pose((1, 2, 3), (4, 5, 6))])
    for fixed in [(0,), ()]:  # with no fixed vertex, the lowest id of the component is held
        out = optimize_pose_graph(start, edges, fixed=fixed)
        np.testing.assert_allclose(out[0], np.eye(4), atol=1e-9)
        np.testing.assert_allclose(out[1, :3, 3], [1.0, 0.0, 0.0], atol=1e-3)
        yaw = Rotation.from_matrix(out[1, :3, :3]).as_rotvec()
        np.testing.assert_allclose(yaw, [0.0, 0.0, 0.2], atol=1e-3)
        np.testing.assert_array_equal(out[2], start[2])  # no edge touches vertex 2
