"""The indoor trust data set and fit (umereg.training.trust_indoor, trust_fit --preset indoor)."""

import argparse
import json

import numpy as np
import pytest

from umereg.errors import InputError

GOOD = {"score": 0.02, "score_runner_up": 0.005, "score_margin": 0.75, "agreement": 0.9, "icp_move_deg": 0.5,
        "icp_move_m": 0.01, "fitness@0.0166667": 0.55, "fitness@0.05": 0.62, "fitness@1": 0.9,
        "inlier_rmse": 0.006, "fitness_reverse": 0.5}
BAD = {"score": 0.008, "score_runner_up": 0.007, "score_margin": 0.1, "agreement": 0.1, "icp_move_deg": 8.0,
       "icp_move_m": 0.3, "fitness@0.0166667": 0.15, "fitness@0.05": 0.35, "fitness@1": 0.8,
       "inlier_rmse": 0.011, "fitness_reverse": 0.12}


def _bench_row(i, rmse, signals, scene="sim-scene-1000"):
    return {"id": f"{scene}/{i}-{i + 1}", "failed": False, "rmse_m": rmse, "rre_deg": 0.1, "rte_m": 0.01,
            "T_est": np.eye(4).tolist(), "metadata": {"scene": scene, "overlap": 0.5},
            "extras": {"confidence": 0.9, "fitness": 0.5,
                       "info": {"passes": 1, "signals": signals, "cpu_times": {"sem": 0.5, "coloring": 0.25}}}}


def test_rows_from_bench_results_label_by_rmse(tmp_path):
    from umereg.training.trust_indoor import RMSE_MAX, rows_from_results

    run = tmp_path / "run"
    run.mkdir()
    rows = [_bench_row(0, 0.001, GOOD), _bench_row(1, 2.5, BAD), _bench_row(2, RMSE_MAX, GOOD),
            {"id": "sim-scene-1000/9-9", "failed": True, "error": "too few points"}]  # raised: no signals
    (run / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = rows_from_results([run], "val_synth")
    assert [r["id"] for r in out] == ["sim-scene-1000/0-1", "sim-scene-1000/1-2", "sim-scene-1000/2-3"]
    assert [r["correct"] for r in out] == [True, False, False]  # the criterion is RMSE < 0.2 m, strictly
    assert all(r["kind"] == "pair" and r["part"] == "val_synth" and r["meta"]["world"] == "sim-scene-1000"
               for r in out)
    assert out[0]["cpu_s"] == pytest.approx(0.75)
    with pytest.raises(InputError, match="no bench results"):
        rows_from_results([tmp_path / "missing"], "val_synth")


def test_training_scenes_leave_out_validation_and_benchmark_scenes(tmp_path):
    from umereg.training.trust_indoor import training_scenes

    for name in ("scene000_ab.npz", "scene127_ab.npz", "scene900_ab.npz", "scene1000_ab.npz", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    assert [s for s, _ in training_scenes(tmp_path)] == [0, 127]


def test_build_train_needs_the_scene_cache(tmp_path):
    from umereg.training.trust_data import _Budget
    from umereg.training.trust_indoor import build_train

    with pytest.raises(InputError, match="indoor training cache"):
        build_train(tmp_path / "rows", 2, 1, 0, _Budget(0), print, cache=tmp_path / "no_cache")


def _rows(n, rng, part, good_share=0.6):
    rows = []
    for i in range(n):
        right = rng.random() < good_share
        base = GOOD if right else BAD
        sig = {k: v * float(rng.uniform(0.8, 1.2)) if k not in ("score_margin", "agreement") else
               min(v * float(rng.uniform(0.8, 1.2)), 1.0) for k, v in base.items()}
        rows.append({"part": part, "id": f"{part}{i}", "kind": "pair", "neg_type": None, "group": f"w{i % 6}",
                     "correct": right, "passes": 1, "signals": sig, "meta": {"world": f"w{i % 6}"}, "cpu_s": 1.0})
    return rows


def test_fit_indoor_writes_a_model_the_indoor_preset_uses(tmp_path):
    import umereg
    from umereg.trust import OPTIONAL, assess
    from umereg.training.trust_fit import fit_command

    rng = np.random.default_rng(0)
    for part, n in (("train", 120), ("val_synth", 40)):
        (tmp_path / f"{part}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in _rows(n, rng, part)))
    out = tmp_path / "trust_indoor.json"
    args = argparse.Namespace(preset="indoor", rows=str(tmp_path), train="train", out=str(out), features=None,
                              lam=None, plot="", free_signs=False, unbalanced=False, argv=["--preset", "indoor"])
    report = fit_command(args)
    model = json.loads(out.read_text())
    assert model["preset"] == "indoor" and "RMSE" in model["label"]
    assert not set(model["features"]) & set(OPTIONAL)  # fragments have no sensors: no free-space signals
    assert model.get("fallback") is None
    cfg = umereg.preset("indoor")
    assert model["scales"]["max_correspondence"] == pytest.approx(cfg.refinement.max_correspondence)
    assert report["val_synth"]["auroc"] > 0.9  # the two kinds of rows are far apart
    p_good, _ = assess(GOOD, 1, cfg, model=out)
    p_bad, v_bad = assess(BAD, 1, cfg, model=out)
    assert p_good > 0.9 > 0.1 > p_bad and v_bad == "fail"
    # the features are measured in the indoor lengths (outdoor ones would look for fitness@0.2)
    with pytest.raises(InputError, match="no fitness at 0.2"):
        assess(GOOD, 1, None, model=out)


def test_indoor_preset_ships_calibrated_coefficients():
    """The shipped indoor coefficients load and give a registration a p_correct."""
    import umereg
    from umereg.trust import assess, load_model

    m = load_model("indoor")
    if m is None:
        pytest.skip("no src/umereg/weights/trust_indoor.json")
    cfg = umereg.preset("indoor")
    p_good, _ = assess(GOOD, 1, cfg)
    p_bad, _ = assess(BAD, 1, cfg)
    assert 0.0 <= p_bad < p_good <= 1.0
