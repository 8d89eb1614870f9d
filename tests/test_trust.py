"""umereg.trust: p_correct from the pipeline's signals, its verdicts, the shipped
coefficients, malformed files, and ``umereg register --min-p``."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from umereg.errors import InputError
from umereg.trust import FEATURES, TrustModel, assess, features, load_model, model_path

# signals of a typical right answer and of a typical wrong one (outdoor: d = 0.2 m)
RIGHT = {"score": 1.2, "score_runner_up": 0.0, "score_margin": 1.0, "agreement": 1.0, "icp_move_deg": 0.3,
         "icp_move_m": 0.2, "n_keypoints_min": 2900.0, "match_dpf_median": 0.8, "sem_points_ratio": 0.9,
         "fitness@0.2": 0.6, "fitness@0.6": 0.85, "fitness@1": 0.9, "inlier_rmse": 0.11, "fitness_reverse": 0.6,
         "freespace_violation": 0.002, "freespace_violation_reverse": 0.003, "freespace_seen": 0.97,
         "freespace_seen_reverse": 0.96, "tilt_deg": 0.8}
WRONG = {"score": 0.4, "score_runner_up": 0.38, "score_margin": 0.05, "agreement": 0.1, "icp_move_deg": 6.0,
         "icp_move_m": 2.5, "n_keypoints_min": 9500.0, "match_dpf_median": 0.9, "sem_points_ratio": 0.7,
         "fitness@0.2": 0.2, "fitness@0.6": 0.4, "fitness@1": 0.5, "inlier_rmse": 0.14, "fitness_reverse": 0.2,
         "freespace_violation": 0.12, "freespace_violation_reverse": 0.09, "freespace_seen": 0.95,
         "freespace_seen_reverse": 0.93, "tilt_deg": 3.0}


@pytest.fixture(scope="module")
def model():
    m = load_model("outdoor")
    assert m is not None, f"the shipped coefficients {model_path('outdoor')} are missing"
    return m


def test_shipped_json_loads_and_p_in_unit_interval(model):
    obj = json.loads(model_path("outdoor").read_text())
    assert obj["features"] == list(model.features)
    for key in ("provenance", "thresholds", "mean", "scale", "coef"):
        assert key in obj
    assert 0.0 <= model.fail <= model.ok <= 1.0
    for sig, passes in ((RIGHT, 1), (WRONG, 2), ({**RIGHT, "inlier_rmse": float("nan")}, 1)):
        p, verdict = assess(sig, passes)
        assert 0.0 <= p <= 1.0
        assert verdict in ("ok", "uncertain", "fail")
    assert assess(RIGHT, 1)[0] > assess(WRONG, 2)[0]


def test_higher_fitness_gives_higher_p(model):
    """Monotone in each fitness (the fit bounds the coefficients' signs)."""
    ps = []
    for f in np.linspace(0.05, 0.8, 12):
        sig = {**WRONG, "fitness@0.2": f, "fitness@0.6": max(f, WRONG["fitness@0.6"]),
               "fitness@1": max(f, WRONG["fitness@1"])}
        ps.append(model.probability(sig, 1))
    assert all(b >= a - 1e-12 for a, b in zip(ps, ps[1:])), ps
    pr = [model.probability({**WRONG, "fitness_reverse": f}, 1) for f in np.linspace(0.05, 0.9, 10)]
    assert all(b >= a - 1e-12 for a, b in zip(pr, pr[1:])), pr
    pa = [model.probability({**WRONG, "agreement": a}, 1) for a in np.linspace(0.1, 1.0, 10)]
    assert all(b >= a - 1e-12 for a, b in zip(pa, pa[1:])), pa
    # more of one scan in the other's free space never makes an answer more trustworthy
    for key in ("freespace_violation", "freespace_violation_reverse"):
        pv = [model.probability({**RIGHT, key: v}, 1) for v in np.linspace(0.0, 0.3, 10)]
        assert all(b <= a + 1e-12 for a, b in zip(pv, pv[1:])), (key, pv)
    # a second pass never makes an answer more trustworthy
    assert model.probability(RIGHT, 2) <= model.probability(RIGHT, 1)


def test_verdict_thresholds(model):
    assert model.verdict(model.ok) == "ok"
    assert model.verdict(min(1.0, model.ok + 1e-6)) == "ok"
    if model.ok > model.fail:
        assert model.verdict((model.ok + model.fail) / 2) == "uncertain"
    if model.fail > 0:
        assert model.verdict(model.fail - 1e-6) == "fail"
    assert model.verdict(float("nan")) == "unknown"
    m = TrustModel.from_dict({**_valid(), "thresholds": {"ok": 0.9, "fail": 0.2}})
    assert [m.verdict(p) for p in (0.95, 0.9, 0.5, 0.2, 0.19)] == ["ok", "ok", "uncertain", "uncertain", "fail"]


def _valid() -> dict:
    return json.loads(model_path("outdoor").read_text())


@pytest.mark.parametrize("mutate, message", [
    (lambda o: o.pop("coef"), "missing key 'coef'"),
    (lambda o: o.update(coef=o["coef"][:-1]), "'coef' must be a list of"),
    (lambda o: o.update(mean=["a"] * len(o["features"])), "'mean' must hold numbers"),
    (lambda o: o.update(scale=[0.0] * len(o["features"])), "'scale' must be positive"),
    (lambda o: o.update(features=["no_such_feature"] + o["features"][1:]), "unknown feature"),
    (lambda o: o.update(thresholds={"ok": 0.2, "fail": 0.8}), "thresholds"),
    (lambda o: o.update(thresholds={"ok": 0.9}), "thresholds"),
    (lambda o: o.update(intercept="x"), "intercept"),
])
def test_malformed_coefficients_raise_clear_error(tmp_path, mutate, message):
    obj = _valid()
    mutate(obj)
    path = tmp_path / "trust.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(InputError, match="trust coefficients") as exc:
        TrustModel.load(path)
    assert message in str(exc.value)
    with pytest.raises(InputError):
        assess(RIGHT, 1, model=path)


def test_not_json_and_missing_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        TrustModel.load(bad)
    with pytest.raises(InputError, match="do not exist"):
        load_model(path=tmp_path / "none.json")


def test_no_signals_or_no_model_is_unknown():
    import umereg

    p, v = assess({}, 1)
    assert math.isnan(p) and v == "unknown"
    p, v = assess(RIGHT, 1, umereg.preset("object"))  # ships no trust coefficients
    assert math.isnan(p) and v == "unknown"


def test_features_are_scale_free():
    """The same geometry at 1/12 scale (indoor lengths) gives the same features."""
    import umereg

    cfg = umereg.preset("indoor")
    d = cfg.refinement.max_correspondence
    k = d / 0.2
    small = {**RIGHT, f"fitness@{d:g}": RIGHT["fitness@0.2"], f"fitness@{3 * d:g}": RIGHT["fitness@0.6"],
             "inlier_rmse": RIGHT["inlier_rmse"] * k,
             "icp_move_m": RIGHT["icp_move_m"] * cfg.selection.agree_rte_m / 2.0}
    for key in ("fitness@0.2", "fitness@0.6"):
        small.pop(key)
    a, b = features(RIGHT, 1), features(small, 1, cfg)
    assert set(a) == set(FEATURES)
    for name in FEATURES:
        if name == "log_icp_move_deg":
            continue  # angles are compared with agree_rre_deg, the same in every preset
        assert a[name] == pytest.approx(b[name], rel=1e-9, abs=1e-12), name
    with pytest.raises(InputError, match="no fitness"):
        features({k: v for k, v in RIGHT.items() if not k.startswith("fitness@")}, 1)


def test_trust_imports_no_training_code():
    code = ("import sys, umereg.trust; bad = [m for m in sys.modules if m.startswith(('umereg.training', "
            "'umereg.benchmarks', 'torch'))]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


# --------------------------------------------------------------------------- CLI --min-p


def test_check_min_p_exit_codes():
    import typer
    from rich.console import Console

    from umereg.cli.register_cmd import EXIT_LOW_TRUST, _check_min_p

    class R:
        p_correct = 0.5

    err = Console(stderr=True, quiet=True)
    _check_min_p(R, None, err)
    _check_min_p(R, 0.5, err)  # p >= min_p passes
    for p, min_p in ((0.5, 0.51), (float("nan"), 0.0)):
        R.p_correct = p
        with pytest.raises(typer.Exit) as exc:
            _check_min_p(R, min_p, err)
        assert exc.value.exit_code == EXIT_LOW_TRUST == 4


@pytest.fixture(scope="module")
def tiny_pair(tmp_path_factory):
    from scenes import sample_scene

    from umereg.geometry import invert_T, make_T, rotation_z, transform_points
    from umereg.io import write_ply

    d = tmp_path_factory.mktemp("trustpair")
    rng = np.random.default_rng(3)
    T = make_T(rotation_z(30.0), [2.0, -1.0, 0.0])
    write_ply(d / "src.ply", transform_points(invert_T(T), sample_scene(rng, 15_000, extent=25.0)))
    write_ply(d / "tgt.ply", sample_scene(rng, 12_000, extent=25.0))
    return d / "src.ply", d / "tgt.ply"


def test_register_min_p_exit_code(tiny_pair):
    src, tgt = tiny_pair
    fast = ("--coloring", "geometric", "--set", "sem.method=voxel", "--set", "n_keypoints=800",
            "--set", "n_hypotheses=800", "--threads", "1")
    r = subprocess.run([sys.executable, "-m", "umereg", "register", str(src), str(tgt), "--json", "--min-p", "1.0",
                        *fast], capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 4), r.stderr
    obj = json.loads(r.stdout)  # the result is printed even when the exit code is 4
    p = obj["p_correct"]
    assert 0.0 <= p <= 1.0 and obj["verdict"] in ("ok", "uncertain", "fail")
    assert r.returncode == (4 if p < 1.0 else 0)
    if r.returncode == 4:
        assert "--min-p" in r.stderr


# --------------------------------------------------------------------------- the fit


def test_fit_metrics_and_sign_bounds():
    from umereg.training.trust_fit import auroc, choose_thresholds, ece, fit_logistic, predict

    y = np.array([0, 0, 1, 1], float)
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), y) == pytest.approx(0.75)
    assert auroc(np.array([0.1, 0.2, 0.3, 0.4]), y) == 1.0
    assert ece(np.array([0.05, 0.05, 0.95, 0.95]), y) == pytest.approx(0.05)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(400, 2))
    yy = (X[:, 0] + 0.3 * rng.normal(size=400) > 0).astype(float)  # feature 1 is noise
    w, b, m, s = fit_logistic(X, yy, 1.0, signs=[1, -1])
    assert w[0] > 1.0 and w[1] <= 0.0
    w2, *_ = fit_logistic(-X, yy, 1.0, signs=[1, 0])  # the right direction is negative: bounded at 0
    assert w2[0] == 0.0
    p = predict(X, w, b, m, s)
    th = choose_thresholds(p, yy)
    assert 0.0 <= th["fail"] <= th["ok"] <= 1.0
    assert np.mean(p[yy == 0] >= th["ok"]) <= 0.01
    assert th["ok"] >= 0.99  # "ok" is ok for the answer at the threshold too (calibrated p)
    perfect = choose_thresholds(np.array([0.1, 0.2, 0.6, 0.7]), np.array([0, 0, 1, 1.0]))
    assert perfect == {"ok": 0.99, "fail": 0.6}  # the rule alone would accept from 0.21


def test_fit_reproduces_shipped_coefficients(tmp_path):
    """The shipped JSON is what `trust_fit fit` makes of the rows in training/trust (when present)."""
    import argparse
    import shutil
    from pathlib import Path

    rows = Path(__file__).resolve().parents[1] / "training" / "trust"
    if not (rows / "train.jsonl").is_file():
        pytest.skip("training/trust/train.jsonl is absent (the trust data set is built by trust_fit build)")
    from umereg.training.trust_fit import fit_command

    for f in rows.glob("*.jsonl"):
        shutil.copy(f, tmp_path / f.name)
    out = tmp_path / "trust.json"
    args = argparse.Namespace(rows=str(tmp_path), train="train", out=str(out), features=None, lam=None, plot="",
                              free_signs=False, unbalanced=False, argv=[])
    fit_command(args)
    new, shipped = json.loads(out.read_text()), _valid()
    assert new["features"] == shipped["features"]
    np.testing.assert_allclose(new["coef"], shipped["coef"], atol=1e-4)
    np.testing.assert_allclose(new["mean"], shipped["mean"], atol=1e-9)
    assert new["thresholds"]["ok"] == shipped["thresholds"]["ok"]
    assert new["thresholds"]["fail"] == shipped["thresholds"]["fail"]
    assert (new.get("fallback") is None) == (shipped.get("fallback") is None)
    if shipped.get("fallback") is not None:
        assert new["fallback"]["features"] == shipped["fallback"]["features"]
        np.testing.assert_allclose(new["fallback"]["coef"], shipped["fallback"]["coef"], atol=1e-4)
        assert new["fallback"]["thresholds"]["ok"] == shipped["fallback"]["thresholds"]["ok"]


def test_evaluate_scores_the_shipped_model_on_held_out_rows(tmp_path, capsys):
    """`trust_fit evaluate` fits nothing: the shipped thresholds, the rows' own labels."""
    import shutil
    from pathlib import Path

    from umereg.training.trust_fit import main

    rows = Path(__file__).resolve().parents[1] / "training" / "trust"
    if not (rows / "val_real.jsonl").is_file():
        pytest.skip("training/trust/val_real.jsonl is absent")
    shutil.copy(rows / "val_real.jsonl", tmp_path / "val_real.jsonl")
    assert main(["evaluate", "--rows", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "evaluation.json").read_text())
    assert report["thresholds"] == {"ok": _valid()["thresholds"]["ok"], "fail": _valid()["thresholds"]["fail"]}
    r = report["val_real"]
    assert r["n"] == r["right"] + r["wrong"] > 0 and 0.5 <= r["auroc"] <= 1.0
    assert sum(v["right"] + v["wrong"] for v in r["verdicts"].values()) == r["n"]
    assert "val_real" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no held-out rows"):
        main(["evaluate", "--rows", str(tmp_path / "empty")])


def test_trust_rows_can_be_built_with_a_candidate_network(tmp_path):
    # re-validating a candidate checkpoint: the rows' registrar takes its weights, and a
    # missing file is an error before anything registers
    import shutil

    from umereg.coloring.factory import packaged_weights
    from umereg.training.trust_data import _registrar

    candidate = tmp_path / "candidate.pt"
    shutil.copy(packaged_weights("outdoor"), candidate)
    _, cfg = _registrar(voxel_sem=False, weights=candidate)
    assert cfg.coloring.kind == "learned" and cfg.coloring.weights == str(candidate)
    assert cfg.n_threads == 1
    _, cfg = _registrar(voxel_sem=False)
    assert cfg.coloring.weights is None  # the packaged network
    with pytest.raises(FileNotFoundError, match="weights file not found"):
        _registrar(voxel_sem=False, weights=tmp_path / "missing.pt")
