"""The failure-anatomy tool (umereg.benchmarks.anatomy) on a small synthetic scene pair."""

from __future__ import annotations

import numpy as np
import pytest

from umereg.benchmarks.anatomy import NEAR, analyse, markdown, summarise
from umereg.config import preset
from umereg.pipeline import Registrar
from test_pipeline import FAST, _scan_pair


def test_anatomy_of_a_registered_pair_and_of_one_with_the_truth_moved():
    src, tgt, T_gt, coloring = _scan_pair(150.0, seed=7)
    reg = Registrar(preset("outdoor").with_overrides(**FAST), coloring=coloring)
    row = analyse(reg, src, tgt, T_gt)
    assert row["ok"] and row["class"] is None
    # every correct hypothesis is also near; the loosest box holds at least as many as the tighter
    assert row["n_correct"] <= row["n_near"][0] <= row["n_near"][1]
    assert row["near_rank"] is not None and row["near_icp_ok"] is True
    assert 0.0 < row["oracle_share"] <= row["oracle_near"][0] <= row["oracle_near"][1] <= 1.0
    assert len(row["oracle_near"]) == len(NEAR) and row["oracle_median_rre_rte"][0] >= 0.0

    # the same registration judged against a "truth" 90 deg away: a failure nothing near
    far = T_gt.copy()
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    far[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ T_gt[:3, :3]
    bad = analyse(reg, src, tgt, far)
    assert not bad["ok"] and bad["class"] is not None
    rows = [{"list": "demo", "id": "a", **row}, {"list": "demo", "id": "b", **bad}]
    summary = summarise(rows)["demo"]
    assert summary["n_pairs"] == 2 and summary["n_ok"] == 1
    assert summary["failures_near_icp_ok"] == int(bool(bad["near_icp_ok"]))
    table = markdown(summarise(rows))
    assert "| demo | 2 | 50.0 % |" in table and "near hypothesis" in table


def test_compare_refuses_a_folder_that_is_not_a_finished_run(tmp_path, capsys):
    from umereg.benchmarks.anatomy import main

    with pytest.raises(SystemExit) as e:
        main(["--compare", str(tmp_path / "nothing"), str(tmp_path)])
    assert e.value.code == 2
    assert "folders with rows.jsonl" in capsys.readouterr().err


def test_indoor_criteria_scale_with_the_voxel_and_judge_by_rmse():
    from umereg.benchmarks.anatomy import CORRECT, OVERLAP_RADIUS, Criteria
    from umereg.geometry import make_T

    out, ind = Criteria.for_preset("outdoor"), Criteria.for_preset("indoor")
    assert out.rmse_max is None and out.correct == CORRECT
    assert ind.correct == pytest.approx((CORRECT[0], CORRECT[1] / 12)) and ind.rmse_max == pytest.approx(0.2)
    assert ind.overlap_radius == pytest.approx(OVERLAP_RADIUS / 12)
    assert all(b == pytest.approx(n[1] / 12) for (a, b), n in zip(ind.near, NEAR))
    pts = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    T_gt = np.eye(4)
    shift = lambda d: make_T(np.eye(3), np.array([d, 0.0, 0.0]))  # noqa: E731
    # indoor: right below an RMSE of 0.2 m, wrong above; outdoor: 0.5 m is within normal precision
    assert ind.registered(shift(0.19), T_gt, pts) and not ind.registered(shift(0.21), T_gt, pts)
    assert out.registered(shift(0.5), T_gt, pts) and not out.registered(shift(0.7), T_gt, pts)


def test_indoor_lists_must_exist_and_not_mix_with_outdoor(tmp_path, capsys):
    from umereg.benchmarks.anatomy import main

    with pytest.raises(SystemExit) as e:
        main(["--lists", "indoor:3DMatch", "kitti", "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "separately" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--lists", "indoor:3DMatch", "--indoor-root", str(tmp_path), "--out", str(tmp_path / "o")])
    assert "make-benchmark --dataset indoor" in str(e.value.code)
