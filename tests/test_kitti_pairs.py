"""The real-KITTI pairs evaluation (``umereg.benchmarks.kitti_pairs``, ``umereg bench-kitti-pairs``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from umereg.benchmarks.kitti_pairs import apply_variant, distance_bin, problems, summarise
from umereg.errors import InputError
from umereg.geometry import invert_T, rotation_angle_deg, transform_points

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "umereg", *map(str, args)], capture_output=True, text=True,
                          timeout=600)


def test_variants_cut_and_tilt_the_source_and_the_ground_truth_absorbs_them():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-40, 40, (5000, 2)), rng.uniform(-2, 3, 5000)])
    cut, S, info = apply_variant(pts, "fov180", np.random.default_rng(3))
    az = (np.degrees(np.arctan2(cut[:, 1], cut[:, 0])) - info["fov_centre_deg"] + 180) % 360 - 180
    assert np.abs(az).max() <= 90.0 and 0.4 < len(cut) / len(pts) < 0.6 and np.allclose(S, np.eye(4))
    tilted, S, info = apply_variant(pts, "tilt15", np.random.default_rng(3))
    assert rotation_angle_deg(S[:3, :3]) == pytest.approx(15.0)
    axis = np.array([np.cos(np.radians(info["tilt_axis_azimuth_deg"])), np.sin(np.radians(info["tilt_axis_azimuth_deg"])), 0])
    np.testing.assert_allclose(S[:3, :3] @ axis, axis, atol=1e-12)  # about a horizontal axis
    T_gt = np.eye(4)
    T_gt[:3, 3] = [5.0, 1.0, 0.2]
    T = T_gt @ invert_T(S)  # the ground truth of the tilted source
    np.testing.assert_allclose(transform_points(T, tilted), transform_points(T_gt, pts), atol=1e-9)
    same, S, info = apply_variant(pts, "none", np.random.default_rng(3))
    assert same is pts and info == {}
    with pytest.raises(InputError, match="variant"):
        apply_variant(pts, "fov90", np.random.default_rng(3))
    assert distance_bin(9.9) == "[0,10)" and distance_bin(30.0) == "[30,50)" and distance_bin(60) is None


def test_problems_are_the_pairs_as_given_then_their_seeded_yaws(tmp_path):
    T = " ".join(f"{v:g}" for v in np.eye(4)[:3].ravel())
    (tmp_path / "pairs.txt").write_text(f"00 000005 000000 0 0 {T}\n00 000015 000000 0 0 {T}\n")
    run = problems(tmp_path, yaw_trials=2)
    assert [(p[1], p[3] == 0.0) for p in run] == [("000005", True), ("000005", False), ("000005", False),
                                                 ("000015", True), ("000015", False), ("000015", False)]
    yaws = np.array([p[3] for p in run if p[3] != 0.0])
    assert np.all((np.abs(yaws) >= 30) & (np.abs(yaws) <= 180))
    assert [p[3] for p in problems(tmp_path, yaw_trials=2)] == [p[3] for p in run]  # seeded: the same every run
    assert len(problems(tmp_path, yaw_trials=0, limit=1)) == 1
    with pytest.raises(InputError, match="pairs.txt"):
        problems(tmp_path / "nowhere", yaw_trials=1)
    with pytest.raises(InputError, match=">= 0"):
        problems(tmp_path, yaw_trials=-1)


def test_summary_counts_recall_per_group_and_distance_bin():
    def row(src, yaw, rre, rte, d):
        return dict(src=src, tgt="000000", yaw=yaw, rre=rre, rte=rte, rre_coarse=rre + 4, rte_coarse=rte, time_s=1.0,
                    timings={"total": 1.0}, distance_m=d)

    rows = [row("000005", 0.0, 0.2, 0.1, 5.0), row("000005", 90.0, 2.0, 0.1, 5.0),  # the second: RRE > 1.5
            row("000015", 0.0, 0.5, 0.5, 15.0), row("000015", -45.0, 0.5, 0.05, 15.0)]
    s = summarise(rows)
    assert s["all"]["n_pairs"] == 4 and s["all"]["rr_normal"] == pytest.approx(0.75)
    assert s["all"]["rr_strict"] == pytest.approx(0.5)  # RRE <= 1 deg and RTE <= 0.1 m: the first and the last
    assert s["as_given"]["rr_normal"] == 1.0 and s["yawed"]["rr_normal"] == pytest.approx(0.5)
    assert s["frame15"]["n_pairs"] == 2 and s["frames0to5"]["n_pairs"] == 2
    assert s["all"]["rr_normal_coarse"] == 0.0 and s["all"]["rr_5deg_2m_coarse"] == pytest.approx(0.75)
    assert s["all"]["by_distance"] == {"[0,10)": {"n_pairs": 2, "rr_normal": 0.5, "rr_5deg_2m": 1.0},
                                       "[10,20)": {"n_pairs": 2, "rr_normal": 1.0, "rr_5deg_2m": 1.0}}


def test_cli_refuses_a_missing_root_and_a_bad_variant_in_one_line(tmp_path):
    res = _cli("bench-kitti-pairs", "--root", tmp_path / "nowhere", "--out", tmp_path / "out")
    assert res.returncode == 2 and "pairs.txt" in res.stderr and "Traceback" not in res.stderr
    (tmp_path / "pairs.txt").write_text("00 000005 000000 0 0 " + " ".join(["0"] * 12) + "\n")
    res = _cli("bench-kitti-pairs", "--root", tmp_path, "--out", tmp_path / "out", "--variant", "fov90")
    assert res.returncode == 2 and "variant" in res.stderr and "Traceback" not in res.stderr
    res = _cli("bench-kitti-pairs", "--root", tmp_path, "--out", tmp_path / "out")  # listed scans are missing
    assert res.returncode == 2 and "000005.bin" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.skipif(not (KITTI / "pairs.txt").is_file(), reason="../shared/data/kitti not present")
def test_the_first_real_pair_registers_as_given_and_yawed(tmp_path):
    res = _cli("bench-kitti-pairs", "--root", KITTI, "--out", tmp_path, "--limit", 1, "--yaw-trials", 1, "--quiet")
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["all"]["n_pairs"] == 2 and summary["all"]["rr_normal"] == 1.0
    rows = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert rows[0]["yaw"] == 0.0 and 30 <= abs(rows[1]["yaw"]) <= 180 and rows[1]["verdict"] == "ok"
    assert json.loads((tmp_path / "config.json").read_text())["coloring"]["kind"]
    assert "all" in res.stdout and "RR normal 100.0 %" in res.stdout
