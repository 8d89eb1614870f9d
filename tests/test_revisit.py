"""Revisiting drives, drifting odometry and loop-closure candidates / evaluation."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from umereg.errors import InputError
from umereg.loopclosure import all_pairs_within, evaluate_loops, propose_candidates, true_loops
from umereg.sim.revisit import drift_odometry, find_revisiting_route, revisit_stats, simulate_revisit_sequence


def _pose(x, y, yaw=0.0, z=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T


def _square_loop(side=40.0, step=2.0, laps=1.25):
    """Counter-clockwise drive around a side x side square, starting at the origin."""
    n = int(round(4 * side * laps / step)) + 1
    out = []
    for k in range(n):
        s = (k * step) % (4 * side)
        e, r = int(s // side), s % side
        x, y = [(r, 0.0), (side, r), (side - r, side), (0.0, side - r)][e]
        out.append(_pose(x, y, e * np.pi / 2))
    return np.stack(out)


def _straight(n, step=2.0):
    return np.stack([_pose(k * step, 0.0) for k in range(n)])


# ------------------------------------------------------------------------ drift


def test_drift_odometry_deterministic_and_drifting():
    T = _square_loop(laps=2.0)  # 320 m
    A = drift_odometry(T, 3)
    B = drift_odometry(T, 3)
    C = drift_odometry(T, 4)
    assert A.shape == T.shape
    np.testing.assert_array_equal(A, B)
    assert not np.allclose(A, C)
    np.testing.assert_array_equal(A[0], T[0])
    RtR = A[:, :3, :3].transpose(0, 2, 1) @ A[:, :3, :3]
    np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-9)
    err = np.linalg.norm(A[:, :3, 3] - T[:, :3, 3], axis=1)
    assert 0 < err[10] < err[80] < err[-1]
    # realistic: a few metres after 320 m, well below 10 %
    assert 0.5 < err[-1] < 0.08 * 320


def test_drift_odometry_without_noise_is_exact_and_bias_turns_left():
    T = _straight(51)  # 100 m
    exact = drift_odometry(T, 0, sigma_t=0, sigma_yaw_deg=0, bias_yaw_deg_per_m=0, scale_bias=0, sigma_rp_deg=0)
    np.testing.assert_allclose(exact, T, atol=1e-9)
    left = drift_odometry(T, 0, sigma_t=0, sigma_yaw_deg=0, bias_yaw_deg_per_m=0.02, scale_bias=0, sigma_rp_deg=0)
    yaw_end = np.degrees(np.arctan2(left[-1, 1, 0], left[-1, 0, 0]))
    assert yaw_end == pytest.approx(2.0, abs=1e-6)  # 0.02 deg/m over 100 m
    assert left[-1, 1, 3] > 0.5  # drifted to the left (+y)
    with pytest.raises(InputError):
        drift_odometry(T[0], 0)


# ------------------------------------------------------------------------ candidates


def test_propose_candidates_square_loop():
    T = _square_loop()  # 200 m around a 40 m square, 2 m steps: frames 80.. revisit frames 0..
    pairs = propose_candidates(T, radius_m=3.0, min_gap_frames=20)
    assert pairs == sorted(pairs) and pairs
    assert all(i < j and j - i >= 20 for i, j in pairs)
    assert (0, 80) in pairs and (1, 81) in pairs
    # only the lap closure (80 frames, +-2 where corners are cut), no near-in-time neighbours
    assert {j - i for i, j in pairs} <= {78, 79, 80, 81, 82}
    p = T[:, :3, 3]
    assert all(np.linalg.norm(p[i] - p[j]) <= 3.0 for i, j in pairs)
    # min_gap above the lap length: only the pairs behind the exact revisit remain
    assert all(j - i >= 81 for i, j in propose_candidates(T, 3.0, 81))
    assert propose_candidates(T, 3.0, 200) == []
    # radius: 0.5 m keeps the exact revisits only
    assert propose_candidates(T, 0.5, 20) == [(k, k + 80) for k in range(len(T) - 80)]
    # max_per_frame: one earlier frame per later frame, the nearest
    one = propose_candidates(T, 3.0, 20, max_per_frame=1)
    assert sorted({j for _, j in one}) == sorted({j for _, j in pairs})
    assert len(one) == len({j for _, j in one})
    assert all(j - i == 80 for i, j in one if j >= 80)  # the exact revisit is the nearest
    assert len(propose_candidates(T, 3.0, 20, max_per_frame=2)) == 2 * len(one)
    # stride: later frames j % stride == 0 only
    st = propose_candidates(T, 3.0, 20, stride=4)
    assert st and all(j % 4 == 0 for _, j in st) and set(st) == {q for q in pairs if q[1] % 4 == 0}
    assert true_loops(T, 3.0, 20) == pairs
    with pytest.raises(InputError):
        propose_candidates(T, -1.0, 20)
    with pytest.raises(InputError):
        propose_candidates(T, 3.0, 20, max_per_frame=0)


def test_all_pairs_within_counts():
    assert all_pairs_within(5, 1, None) == [(i, j) for i in range(5) for j in range(i + 1, 5)]
    assert len(all_pairs_within(100, 10, None)) == sum(100 - d for d in range(10, 100))
    pairs = all_pairs_within(100, 10, 20)
    assert len(pairs) == sum(100 - d for d in range(10, 21))
    assert all(10 <= j - i <= 20 for i, j in pairs) and pairs == sorted(pairs)
    assert all_pairs_within(10, 10, None) == []
    assert all_pairs_within(10, 3, 3) == [(i, i + 3) for i in range(7)]


# ------------------------------------------------------------------------ evaluation


def test_evaluate_loops_precision_recall():
    T = _square_loop()
    truth = true_loops(T, 3.0, 20)
    cands = truth[:10] + [(0, 40), (5, 30)]  # 10 true loops and 2 non-loops
    gt = lambda i, j: np.linalg.inv(T[i]) @ T[j]  # noqa: E731
    i0, j0 = truth[0]
    i1, j1 = truth[1]
    i2, j2 = truth[2]
    wrong = gt(i1, j1) @ _pose(3.0, 0.0)  # 3 m off
    acc = [(i0, j0, gt(i0, j0) @ _pose(0.5, 0.2, np.radians(1.0))),  # correct within 5 deg / 2 m
           (i1, j1, wrong),  # true loop, wrong transform -> FP
           (40, 0, np.linalg.inv(gt(0, 40))),  # correct transform of a non-loop (given as j, i) -> TP, beyond radius
           (j2, i2, np.linalg.inv(gt(i2, j2)))]  # true loop given reversed -> TP
    r = evaluate_loops(acc, cands, T, 3.0, 20)
    assert r["n_accepted"] == 4 and r["tp"] == 3 and r["fp"] == 1
    assert r["tp_beyond_radius"] == 1
    assert r["n_true_loops"] == len(truth) and r["n_true_in_candidates"] == 10 and r["n_candidates"] == 12
    assert r["precision"] == pytest.approx(3 / 4)
    assert r["recall"] == pytest.approx(2 / 10)
    assert r["recall_all"] == pytest.approx(2 / len(truth))
    rows = {(p["i"], p["j"]): p for p in r["per_pair"]}
    assert rows[(0, 40)]["correct"] and not rows[(0, 40)]["true_loop"]
    assert rows[(i1, j1)]["rte_m"] == pytest.approx(3.0) and not rows[(i1, j1)]["correct"]
    # a rotation error beyond the threshold is wrong too
    r2 = evaluate_loops([(i0, j0, gt(i0, j0) @ _pose(0, 0, np.radians(6.0)))], cands, T, 3.0, 20)
    assert r2["tp"] == 0 and r2["fp"] == 1
    # nothing accepted: precision undefined, recall 0
    r3 = evaluate_loops([], cands, T, 3.0, 20)
    assert np.isnan(r3["precision"]) and r3["recall"] == 0.0
    with pytest.raises(InputError):
        evaluate_loops([acc[0], acc[0]], cands, T, 3.0, 20)


# ------------------------------------------------------------------------ simulated drives


def test_find_revisiting_route_revisits():
    from umereg.sim.trajectory import generate_trajectory
    from umereg.sim.world import cached_world

    s = find_revisiting_route(0, 120, 4.0, 30, 10.0, seeds=range(0, 40))
    T = generate_trajectory(cached_world(0), 120, s, step=4.0)
    st = revisit_stats(T, 30, 10.0)
    assert st["n_sites"] >= 3 and st["n_pairs"] >= 3
    assert len(true_loops(T, 10.0, 30)) == st["n_pairs"]
    sites = T[st["sites"], :3, 3]
    assert np.min(np.linalg.norm(sites[:, None] - sites[None], axis=2) + 1e9 * np.eye(len(sites))) > 20.0
    with pytest.raises(InputError):  # far too short to revisit
        find_revisiting_route(0, 20, 4.0, 30, 10.0, seeds=range(3))


def test_simulate_revisit_sequence_tiny(tmp_path):
    from umereg.datasets.kitti import read_kitti_calib, read_kitti_poses, velodyne_poses

    t0 = time.perf_counter()
    seq = simulate_revisit_sequence(tmp_path, frames=6, step=2.0, sensor="vlp16", seed=0, progress=False)
    elapsed = time.perf_counter() - t0
    assert elapsed < 20.0, f"took {elapsed:.1f} s"
    odo = np.loadtxt(seq / "odometry.txt")
    assert odo.shape == (6, 12)
    assert len(list((seq / "velodyne").glob("*.bin"))) == 6
    meta = json.loads((seq / "revisit.json").read_text())
    assert meta["route_seed"] == 0 and meta["route_seed_source"] == "given" and meta["frames"] == 6
    assert meta["drift"]["sigma_t"] > 0 and "seed" in meta["drift"]
    sim = json.loads((seq / "sim.json").read_text())
    assert sim["step"] == 2.0 and sim["seed"] == 0
    # odometry is velodyne-frame: its first pose is the ground-truth velodyne pose, no calib needed
    gt = velodyne_poses(read_kitti_poses(tmp_path / "poses" / "00.txt"), read_kitti_calib(seq / "calib.txt"))
    np.testing.assert_allclose(odo[0].reshape(3, 4), gt[0][:3], atol=1e-8)
    assert not np.allclose(odo[-1].reshape(3, 4), gt[-1][:3], atol=1e-4)  # it drifts
    # simulate_sequence records step only when it is given
    from umereg.sim.writer import simulate_sequence

    plain = simulate_sequence(tmp_path / "plain", frames=1, sensor="vlp16", seed=0, progress=False)
    assert "step" not in json.loads((plain / "sim.json").read_text())
    # deterministic
    seq2 = simulate_revisit_sequence(tmp_path / "b", frames=6, step=2.0, sensor="vlp16", seed=0, progress=False)
    assert (seq2 / "odometry.txt").read_text() == (seq / "odometry.txt").read_text()
