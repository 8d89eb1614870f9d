"""``umereg loops`` on a simulated revisiting drive: candidates from drifting odometry,
verification, g2o / CSV / trajectories, precision and recall against the simulator."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from umereg.batch.loops import accepted_rows, candidate_pairs, list_scans, read_poses
from umereg.errors import InputError
from umereg.posegraph import read_g2o

UMEREG = [sys.executable, "-m", "umereg"]
FAST = ["--set", "keypoints.first_pass=0", "--set", "keypoints.n_keypoints=3000", "--set", "matching.n_hypotheses=800"]
FRAMES = 80


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    from umereg.sim.revisit import simulate_revisit_sequence

    root = tmp_path_factory.mktemp("drive")
    seq = simulate_revisit_sequence(root, frames=FRAMES, sensor="hdl64", world_seed=0, min_gap_frames=30,
                                    radius_m=10.0, progress=False)
    return root, seq


def _run(args):
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    return subprocess.run(UMEREG + args, capture_output=True, text=True, env=env, timeout=900)


def test_loops_on_a_revisiting_drive(drive, tmp_path):
    root, seq = drive
    out = tmp_path / "loops"
    res = _run(["loops", str(seq), "--poses", str(seq / "odometry.txt"), "--gt", str(root / "poses" / "00.txt"),
                "--gt-calib", str(seq / "calib.txt"), "--radius", "10", "--min-gap", "30", "--max-per-frame", "1",
                "--stride", "8", "--workers", "1", "--out", str(out), "-q", *FAST])
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "loops.json").read_text())
    ev = summary["evaluation"]
    assert summary["n_candidates"] >= 2
    assert ev["fp"] == 0 and ev["tp"] == summary["n_accepted"] >= 1  # no wrong closure accepted
    # what the odometry check rejects is wrong (today: the 180-deg flip of the road driven back, frames 0 / 72)
    rows_ = [json.loads(ln) for ln in (out / "batch" / "rows.jsonl").read_text().splitlines()]
    vetoed = [r for r in rows_ if r["ok"] and r["verdict"] == "ok" and r["init_rre_deg"] > 20.0]
    assert len(vetoed) == summary["rejected_by_odometry_check"]
    assert not any(r["success_normal"] for r in vetoed)
    assert ev["recall"] >= 0.5
    poses, edges = read_g2o(out / "loops.g2o")
    assert len(poses) == FRAMES
    kinds = [e.j - e.i == 1 for e in edges]
    assert sum(kinds) == FRAMES - 1 and len(edges) - sum(kinds) == summary["n_accepted"]
    rows = [json.loads(ln) for ln in (out / "batch" / "rows.jsonl").read_text().splitlines()]
    assert len(rows) == summary["n_candidates"] and all("init_rte_m" in r for r in rows if r["ok"])
    assert (out / "loops.csv").read_text().startswith("i,j,kind,")
    # the same command again resumes: nothing registered twice
    again = _run(["loops", str(seq), "--poses", str(seq / "odometry.txt"), "--radius", "10", "--min-gap", "30",
                  "--max-per-frame", "1", "--stride", "8", "--workers", "1", "--out", str(out), "-q", *FAST])
    assert again.returncode == 0, again.stderr
    assert "earlier run" in again.stdout


def test_optimised_trajectory_is_closer_to_the_truth(drive, tmp_path):
    pytest.importorskip("gtsam")
    root, seq = drive
    out = tmp_path / "opt"
    res = _run(["loops", str(seq), "--poses", str(seq / "odometry.txt"), "--gt", str(root / "poses" / "00.txt"),
                "--gt-calib", str(seq / "calib.txt"), "--radius", "10", "--min-gap", "30", "--max-per-frame", "1",
                "--stride", "8", "--workers", "1", "--optimize", "--out", str(out), "-q", *FAST])
    assert res.returncode == 0, res.stderr
    traj = json.loads((out / "evaluation.json").read_text())["trajectory"]
    assert traj["optimized"]["rmse_m"] < traj["odometry"]["rmse_m"]
    P = read_poses(out / "trajectory_optimized.kitti.txt")
    assert P.shape == (FRAMES, 4, 4)
    assert len((out / "trajectory_optimized.tum.txt").read_text().splitlines()) == FRAMES


def test_candidates_and_bad_input(drive, tmp_path):
    root, seq = drive
    scans = list_scans(seq)
    odo = read_poses(seq / "odometry.txt")
    gt = read_poses(root / "poses" / "00.txt", seq / "calib.txt")
    np.testing.assert_allclose(odo[0], gt[0], atol=1e-9)  # odometry starts at the true pose
    cands, pairs = candidate_pairs(scans, odo, radius_m=10, min_gap=30, max_per_frame=None, stride=1,
                                   all_pairs_within=None, gt_poses=gt)
    assert cands and all(j - i >= 30 for i, j in cands)
    p = pairs[0]
    i, j = cands[0]
    assert p.source.path == str(scans[j]) and p.target.path == str(scans[i])  # source j into target i
    np.testing.assert_allclose(p.T_init, np.linalg.inv(odo[i]) @ odo[j])
    band, _ = candidate_pairs(scans, None, radius_m=10, min_gap=70, max_per_frame=None, stride=1, all_pairs_within=0)
    assert band == [(i, j) for i in range(FRAMES) for j in range(i + 70, FRAMES)]
    with pytest.raises(InputError, match="--all-pairs-within"):
        candidate_pairs(scans, None, radius_m=10, min_gap=30, max_per_frame=None, stride=1, all_pairs_within=None)
    with pytest.raises(InputError, match="must match"):
        candidate_pairs(scans[:-1], odo, radius_m=10, min_gap=30, max_per_frame=None, stride=1, all_pairs_within=None)
    row = {"ok": True, "p_correct": 0.9, "verdict": "uncertain", "init_rre_deg": 3.0, "init_rte_m": 4.0}
    assert accepted_rows([row], 0.8) == ([row], 0)
    assert accepted_rows([row], None) == ([], 0)
    assert accepted_rows([dict(row, init_rre_deg=170.0)], 0.8, 20.0) == ([], 1)  # a U-turn flip: vetoed
    assert accepted_rows([row], 0.8, 20.0, 2.0) == ([], 1)
    # CLI: clear one-line errors
    res = _run(["loops", str(seq), "--out", str(tmp_path / "x"), "-q"])
    assert res.returncode == 2 and "--all-pairs-within" in res.stderr and "Traceback" not in res.stderr
    res = _run(["loops", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x"), "-q", "--all-pairs-within", "0"])
    assert res.returncode == 2 and "does not exist" in res.stderr
    res = _run(["loops", str(seq), "--poses", str(seq / "odometry.txt"), "--radius", "0.2", "--out",
                str(tmp_path / "x"), "-q"])
    assert res.returncode == 2 and "no loop-closure candidates" in res.stderr
