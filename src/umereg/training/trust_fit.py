"""Fit ``umereg.trust`` on the trust data set and report (issue "Answers you can trust").

    python -m umereg.training.trust_fit build --part train|val_synth|val_real [--weights W]  # umereg.training.trust_data
    python -m umereg.training.trust_fit fit      # -> src/umereg/weights/trust_outdoor.json
    python -m umereg.training.trust_fit resignal # add signals new since a row was built (no registration)
    python -m umereg.training.trust_fit evaluate --rows DIR   # the shipped model on rebuilt held-out rows
    python -m umereg.training.trust_fit build|fit|evaluate --preset indoor ...  # depth fragments:
        # rows in training/trust_indoor (umereg.training.trust_indoor), -> src/umereg/weights/trust_indoor.json

``fit`` reads only the rows of ``training/trust/*.jsonl`` (``umereg.training.trust_data``;
it never registers, so it can be redone at no cost): it standardises the features of
``umereg.trust.FEATURES`` (or ``--features``), fits an L2-regularised, sign-bounded
logistic regression on ``train`` (lambda by 5-fold cross-validation grouped by world),
picks the thresholds on the cross-validated training predictions and reports AUROC, ECE
(10 bins), the reliability diagram and the accepted shares at the ``ok`` threshold on the
held-out parts.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import sys
from pathlib import Path

import numpy as np

from umereg.training.trust_data import (  # noqa: F401 - the CLI's build goes through here
    CACHE_DIR,
    MODEL_OUT,
    PARTS,
    ROWS_DIR,
    _Budget,
    _json_default,
    build_train,
    build_val_real,
    build_val_synth,
    load_rows,
    resignal,
)

# =========================================================================== fit


def design(rows: list[dict], names: tuple[str, ...], scales=None) -> tuple[np.ndarray, np.ndarray]:
    """Features (``umereg.trust.features``, lengths in the preset's ``scales``; None: outdoor) and labels."""
    from umereg.trust import features

    X = np.array([[features(r["signals"], r["passes"], scales, names)[n] for n in names] for r in rows],
                 dtype=np.float64)
    y = np.array([1.0 if r["correct"] else 0.0 for r in rows])
    return X, y


# The direction each feature may act in (the fit bounds its coefficient's sign), so that
# p_correct can only rise with the evidence: more points on each other, sharper, more
# hypotheses agreeing, a larger score lead; less ICP motion, no second pass, fewer points
# in the other scan's free space, not upside down.
SIGNS = {"logit_fitness": 1, "logit_fitness_reverse": 1, "logit_sharpness": 1, "inlier_rmse_rel": -1,
         "agreement": 1, "score_margin": 1, "log_icp_move_deg": -1, "log_icp_move_m": -1, "second_pass": -1,
         "logit_freespace_violation": -1, "logit_freespace_violation_reverse": -1, "upside_down": -1}


def fit_logistic(X: np.ndarray, y: np.ndarray, lam: float, signs: list[int] | None = None, balanced: bool = False
                 ) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """L2-regularised logistic regression on standardised features (intercept unpenalised):
    minimises sum_i c_i logloss_i + lam/2 ||w||^2, each w_i >= 0 / <= 0 where ``signs``
    says +1 / -1 (0: free). ``balanced``: c_i = n / (2 n_class(i)), i.e. right and wrong
    answers weigh the same in all (p_correct for even prior odds); else c_i = 1.
    Returns (w, b, mean, scale)."""
    from scipy.optimize import minimize

    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 1e-9] = 1.0
    Z = (X - mean) / scale
    n, d = Z.shape
    if balanced:
        n1 = max(float(y.sum()), 1.0)
        n0 = max(float(n - y.sum()), 1.0)
        c = np.where(y == 1, n / (2 * n1), n / (2 * n0))
    else:
        c = np.ones(n)

    def f(theta):
        w, b = theta[:d], theta[d]
        z = Z @ w + b
        # log(1 + e^z) - y z, stably
        loss = np.sum(c * (np.logaddexp(0.0, z) - y * z)) + 0.5 * lam * w @ w
        p = 1.0 / (1.0 + np.exp(-z))
        g = np.concatenate([Z.T @ (c * (p - y)) + lam * w, [np.sum(c * (p - y))]])
        return loss, g

    signs = list(signs) if signs is not None else [0] * d
    bounds = [(0.0, None) if sg > 0 else (None, 0.0) if sg < 0 else (None, None) for sg in signs] + [(None, None)]
    res = minimize(f, np.zeros(d + 1), jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": 5000})
    return res.x[:d], float(res.x[d]), mean, scale


def predict(X: np.ndarray, w: np.ndarray, b: float, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    z = ((X - mean) / scale) @ w + b
    return 1.0 / (1.0 + np.exp(-z))


def cv_predict(X: np.ndarray, y: np.ndarray, groups: np.ndarray, lam: float, k: int = 5, seed: int = 0,
               signs: list[int] | None = None, balanced: bool = False) -> np.ndarray:
    """Out-of-fold probabilities, folds by group (a world's pairs and negatives stay together)."""
    ug = np.unique(groups)
    rng = np.random.default_rng(seed)
    fold_of = {g: i % k for i, g in enumerate(rng.permutation(ug))}
    folds = np.array([fold_of[g] for g in groups])
    p = np.zeros(len(y))
    for i in range(k):
        te = folds == i
        if not te.any():
            continue
        w, b, m, s = fit_logistic(X[~te], y[~te], lam, signs, balanced)
        p[te] = predict(X[te], w, b, m, s)
    return p


def auroc(p: np.ndarray, y: np.ndarray) -> float:
    """Probability that a random right answer outranks a random wrong one (ties count half)."""
    from scipy.stats import rankdata

    pos, neg = y == 1, y == 0
    if not pos.any() or not neg.any():
        return float("nan")
    r = rankdata(p)
    return float((r[pos].sum() - pos.sum() * (pos.sum() + 1) / 2) / (pos.sum() * neg.sum()))


def ece(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error, equal-width bins on [0, 1]: sum_b n_b/n |mean(y_b) - mean(p_b)|."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    total = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            total += m.sum() / len(p) * abs(y[m].mean() - p[m].mean())
    return float(total)


def clopper_pearson(k: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    from scipy.stats import beta

    if n == 0:
        return float("nan"), float("nan")
    lo = 0.0 if k == 0 else float(beta.ppf(alpha / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - alpha / 2, k + 1, n - k))
    return lo, hi


def accepted(p: np.ndarray, y: np.ndarray, t: float) -> dict:
    wrong, right = y == 0, y == 1
    kw, kr = int((p[wrong] >= t).sum()), int((p[right] >= t).sum())
    nw, nr = int(wrong.sum()), int(right.sum())
    return {"wrong_accepted": kw, "wrong": nw, "wrong_accepted_share": kw / nw if nw else float("nan"),
            "wrong_accepted_ci95": clopper_pearson(kw, nw),
            "right_accepted": kr, "right": nr, "right_accepted_share": kr / nr if nr else float("nan"),
            "right_accepted_ci95": clopper_pearson(kr, nr)}


# "ok" must also mean ok for the one answer at the threshold: p_correct is calibrated, so an
# answer at p has a 1 - p chance of being wrong (at even prior odds). A well-separating model
# can meet the "<= 1 % of the wrong answers" rule at p ~ 0.6, where every other accepted answer
# near the threshold is wrong: loop closure accepts on "ok", and one wrong closure bends a map.
OK_MIN_P = 0.99


def choose_thresholds(p: np.ndarray, y: np.ndarray, max_wrong: float = 0.01, max_right_failed: float = 0.01,
                      ok_min_p: float = OK_MIN_P) -> dict:
    """``ok``: the lowest threshold accepting at most ``max_wrong`` of the wrong answers, and
    at least ``ok_min_p``; ``fail``: the highest one below which at most ``max_right_failed``
    of the right ones fall (both on the given - cross-validated training - probabilities,
    rounded to 0.01)."""
    wrong, right = np.sort(p[y == 0])[::-1], np.sort(p[y == 1])
    k = int(math.floor(max_wrong * len(wrong)))  # wrong answers that may be accepted
    t_ok = float(wrong[k]) + 1e-9 if k < len(wrong) else 0.0  # accept strictly above the (k+1)-th highest wrong
    t_ok = max(math.ceil(t_ok * 100) / 100, ok_min_p)
    j = int(math.floor(max_right_failed * len(right)))
    t_fail = float(right[j]) if j < len(right) else 1.0
    t_fail = math.floor(t_fail * 100) / 100
    t_fail = min(t_fail, t_ok)
    return {"ok": min(t_ok, 1.0), "fail": max(t_fail, 0.0)}


def reliability_plot(sets: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str, bins: int = 10,
                     thresholds: dict | None = None, right: str = "1.5 deg, 0.6 m") -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, (ax, axh) = plt.subplots(2, 1, figsize=(5.2, 6.4), gridspec_kw={"height_ratios": [3, 1]}, sharex=True)
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    edges = np.linspace(0, 1, bins + 1)
    for (name, (p, y)), mk in zip(sets.items(), "osD^v"):
        idx = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
        xs, ys, ns = [], [], []
        for b in range(bins):
            m = idx == b
            if m.any():
                xs.append(p[m].mean())
                ys.append(y[m].mean())
                ns.append(m.sum())
        line, = ax.plot(xs, ys, lw=1.0, label=f"{name} (n={len(p)}, ECE {ece(p, y, bins):.3f})")
        ax.scatter(xs, ys, s=[12 + 6 * n for n in ns], marker=mk, color=line.get_color(), alpha=0.8)
        axh.hist(p, bins=edges, histtype="step", lw=1.2, label=name)
    for name, t in (thresholds or {}).items():
        if isinstance(t, (int, float)):
            for a in (ax, axh):
                a.axvline(t, color="grey", lw=0.8, ls=":")
            ax.text(t, 0.02, f" {name}", fontsize=7, color="grey", rotation=90, va="bottom", ha="right")
    ax.set_ylabel(f"share right ({right})")
    ax.set_title(title + "\nmarker area ~ answers in the bin", fontsize=9)
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    axh.set_xlabel("p_correct (10 equal-width bins)")
    axh.set_ylabel("answers")
    axh.set_yscale("log")
    axh.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


CURVE = (0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99)


def _metrics(p: np.ndarray, y: np.ndarray, thresholds: dict, rows: list[dict] | None = None) -> dict:
    verdict = np.where(p >= thresholds["ok"], "ok", np.where(p < thresholds["fail"], "fail", "uncertain"))
    by_kind = {}
    if rows is not None:
        kinds = np.array([r["neg_type"] or ("pair_right" if r["correct"] else "pair_wrong") for r in rows])
        for k in sorted(set(kinds)):
            m = kinds == k
            by_kind[k] = {"n": int(m.sum()), "p_min": float(p[m].min()), "p_median": float(np.median(p[m])),
                          "p_max": float(p[m].max())}
    wrong, right = p[y == 0], p[y == 1]
    # post hoc, for information: the lowest threshold accepting no wrong answer of this set
    t0 = float(wrong.max()) + 1e-9 if len(wrong) else 0.0
    return {"by_kind": by_kind,
            "curve": [{"t": t, "wrong_accepted": int((wrong >= t).sum()), "right_accepted": int((right >= t).sum())}
                      for t in CURVE],
            "post_hoc_zero_wrong": {"t": t0, "right_accepted_share": float((right >= t0).mean()) if len(right) else None},
            **{"n": int(len(y)), "right": int(y.sum()), "wrong": int((1 - y).sum()), "auroc": auroc(p, y),
            "ece10": ece(p, y), "brier": float(np.mean((p - y) ** 2)), "at_ok": accepted(p, y, thresholds["ok"]),
            "verdicts": {v: {"right": int(((verdict == v) & (y == 1)).sum()), "wrong": int(((verdict == v) & (y == 0)).sum())}
                         for v in ("ok", "uncertain", "fail")}}}


def _fit_model(train: list[dict], names: tuple[str, ...], args) -> tuple[dict, np.ndarray, np.ndarray, list[dict], dict]:
    """One model on ``names``: lambda by grouped 5-fold CV, the CV predictions, the fit on all
    rows, the thresholds. Rows with a NaN feature (an optional signal absent) are left out.
    Returns (coefficients dict, p_cv, y, the rows used, {"lambda", "cv_logloss"})."""
    X, y = design(train, names, _scales(args.preset))
    keep = np.all(np.isfinite(X), axis=1)
    if not keep.all():
        print(f"fit: {int((~keep).sum())} training rows without {', '.join(names)} left out", flush=True)
    rows = [r for r, k in zip(train, keep) if k]
    X, y = X[keep], y[keep]
    groups = np.array([str(r["meta"].get("world", r["meta"].get("world_src"))) for r in rows])
    signs = [SIGNS.get(n, 0) for n in names] if not args.free_signs else None
    balanced = not args.unbalanced
    cw = np.where(y == 1, len(y) / (2 * y.sum()), len(y) / (2 * (len(y) - y.sum()))) if balanced else np.ones(len(y))
    lams = [0.01, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0]
    cv = {}
    for lam in lams:
        pc = np.clip(cv_predict(X, y, groups, lam, signs=signs, balanced=balanced), 1e-6, 1 - 1e-6)
        cv[lam] = float(-np.mean(cw * (y * np.log(pc) + (1 - y) * np.log(1 - pc))))
    lam = args.lam if args.lam is not None else min(cv, key=cv.get)
    p_cv = cv_predict(X, y, groups, lam, signs=signs, balanced=balanced)
    w, b, mean, scale = fit_logistic(X, y, lam, signs, balanced)
    thresholds = choose_thresholds(p_cv, y)
    model = {
        "format": "umereg.trust/1", "preset": args.preset, "model": "logistic regression on standardised features, L2, coefficient signs bounded (see signs)",
        "signs": [SIGNS.get(n, 0) for n in names] if signs else None,
        "label": LABELS[args.preset],
        "prior": "even odds (right and wrong training answers weighted to equal totals)" if balanced else
                 "the training mix's share of right answers",
        "features": list(names), "coef": [float(v) for v in w], "intercept": b,
        "mean": [float(v) for v in mean], "scale": [float(v) for v in scale],
        "thresholds": {**thresholds, "rule": "ok: p >= ok; fail: p < fail; else uncertain. ok = lowest threshold "
                                              f"accepting <= 1 % of the wrong answers and >= {OK_MIN_P}, fail = highest "
                                              "leaving <= 1 % of "
                                              "the right ones below it, both on 5-fold (by world) cross-validated "
                                              "training predictions"},
        "scales": dict(vars(_scales(args.preset))),
    }
    return model, p_cv, y, rows, {"lambda": lam, "cv_logloss": {str(k): v for k, v in cv.items()}}


def _held_out(tm, rows_dir: Path, thresholds: dict, sets: dict | None = None, preset: str = "outdoor") -> dict:
    """Metrics of the model ``tm`` on the held-out parts (and their union)."""
    report, ps = {}, {}
    scales = _scales(preset)
    for part in ("val_synth", "val_real"):
        rows = load_rows([rows_dir / f"{part}.jsonl"])
        if not rows:
            continue
        pv = np.array([tm.probability(r["signals"], r["passes"], scales) for r in rows])
        yv = np.array([1.0 if r["correct"] else 0.0 for r in rows])
        report[part] = _metrics(pv, yv, thresholds, rows)
        ps[part] = (pv, yv)
        if sets is not None:
            sets[{"val_synth": "held-out synthetic", "val_real": REAL_NAME[preset]}[part]] = (pv, yv)
    if len(ps) == 2:
        report["val_all"] = _metrics(np.concatenate([ps["val_synth"][0], ps["val_real"][0]]),
                                     np.concatenate([ps["val_synth"][1], ps["val_real"][1]]), thresholds)
    return report


LABELS = {"outdoor": "RRE <= 1.5 deg and RTE <= 0.6 m (negatives: always wrong)",
          "indoor": "RMSE of the source points under the answer against the ground truth < 0.2 m (3DMatch's "
                    "registration criterion; negatives: always wrong)"}
REAL_NAME = {"outdoor": "real KITTI", "indoor": "real 3DMatch"}


def _scales(preset: str):
    """The lengths the features of ``preset``'s registrations are measured in (umereg.trust.Scales)."""
    from umereg.config import preset as make_preset
    from umereg.trust import Scales

    return Scales.of(make_preset(preset))


def _data_note(preset: str, rows_dir: Path, train_parts: list[str]) -> dict:
    train = ", ".join(f"{rows_dir}/{p}.jsonl" for p in train_parts)
    if preset == "indoor":
        return {"train": train + " (fragment pairs of simulated training scenes < 900, both overlap bands, random "
                                 "SO(3) turns, cross-scene negatives; indoor preset)",
                "held_out": f"{rows_dir}/val_synth.jsonl (the held-out indoor lists, scenes >= 1000, from umereg "
                            f"bench runs, + cross-scene negatives), {rows_dir}/val_real.jsonl (real 3DMatch pairs "
                            "from a bench run, + mirrored and cross-domain negatives)"}
    return {"train": train + " (train: raw scans simulated in training worlds < 900, full outdoor pipeline; train_sem: "
                             f"cached SEM points of {CACHE_DIR}, sem.method=voxel)",
            "held_out": f"{rows_dir}/val_synth.jsonl (synthetic_v1 kitti/rotkitti/lokitti, worlds >= 1000), "
                        f"{rows_dir}/val_real.jsonl (real KITTI 00, pairs.txt)"}


def fit_command(args) -> dict:
    from umereg.trust import FEATURES, OPTIONAL, TrustModel

    if getattr(args, "preset", None) is None:
        args.preset = "outdoor"

    rows_dir = Path(args.rows)
    train_parts = args.train.split(",")
    train = load_rows([rows_dir / f"{p}.jsonl" for p in train_parts])
    if not train:
        raise SystemExit(f"no training rows under {rows_dir} (run `build --part train` first)")
    if args.features:
        names = tuple(args.features.split(","))
    else:  # indoor registrations have no sensors, hence none of the optional (free-space, tilt) signals
        names = tuple(FEATURES) if args.preset == "outdoor" else tuple(n for n in FEATURES if n not in OPTIONAL)
    model, p_cv, y, used, fit_info = _fit_model(train, names, args)
    thresholds = {k: model["thresholds"][k] for k in ("ok", "fail")}
    lam = fit_info["lambda"]
    fallback_report = None
    base = tuple(n for n in names if n not in OPTIONAL)
    if base != names and not getattr(args, "no_fallback", False):
        # for registrations without the optional signals: the same fit on the other features
        fb, fb_cv, fb_y, fb_used, fb_info = _fit_model(train, base, args)
        model["fallback"] = {k: v for k, v in fb.items() if k not in ("format", "preset", "model", "label", "prior")}
        fb_th = {k: fb["thresholds"][k] for k in ("ok", "fail")}
        fallback_report = {"features": list(base), **fb_info, "train_cv": _metrics(fb_cv, fb_y, fb_th, fb_used),
                           **_held_out(TrustModel.from_dict(fb), rows_dir, fb_th, preset=args.preset)}
    TrustModel.from_dict(model)  # validate before writing
    report = {"train_cv": _metrics(p_cv, y, thresholds, used), **fit_info}
    sets = {"train (5-fold CV)": (p_cv, y)}
    tm = TrustModel.from_dict(model)
    report.update(_held_out(tm, rows_dir, thresholds, sets, preset=args.preset))
    if fallback_report is not None:
        report["fallback"] = fallback_report
    counts = {}
    for part in PARTS:
        rows = load_rows([rows_dir / f"{part}.jsonl"])
        c: dict[str, int] = {}
        for r in rows:
            key = "pair_right" if r["kind"] == "pair" and r["correct"] else "pair_wrong" if r["kind"] == "pair" \
                else f"negative_{r['neg_type']}"
            c[key] = c.get(key, 0) + 1
        c["cpu_s"] = round(sum(r.get("cpu_s", 0.0) for r in rows), 1)
        counts[part] = c
    model["provenance"] = {
        "date": _dt.date.today().isoformat(),
        "command": "python -m umereg.training.trust_fit fit " + " ".join(args.argv),
        "data": _data_note(args.preset, rows_dir, train_parts),
        "fitted_on": train_parts, "counts": counts, "lambda": lam,
        "train_cv": {k: report["train_cv"][k] for k in ("auroc", "ece10", "n")},
        "held_out": {part: {k: report[part][k] for k in ("auroc", "ece10", "n")} for part in ("val_synth", "val_real")
                     if part in report},
    }
    report["counts"] = counts
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(model, indent=1) + "\n")
    (rows_dir / "report.json").write_text(json.dumps(report, indent=1, default=_json_default) + "\n")
    if args.plot:
        reliability_plot(sets, Path(args.plot), f"p_correct reliability (features: {len(names)}, lambda {lam:g})",
                         thresholds={k: thresholds[k] for k in ("ok", "fail")},
                         right="RMSE < 0.2 m" if args.preset == "indoor" else "1.5 deg, 0.6 m")
    return report


def evaluate_command(args) -> dict:
    """The shipped (or ``--model``) coefficients and thresholds, unchanged, on the held-out
    rows of ``--rows`` (e.g. rows rebuilt after a pipeline change): nothing is fitted."""
    from umereg.trust import TrustModel

    if getattr(args, "preset", None) is None:
        args.preset = "outdoor"
    path = Path(args.model)
    if not path.is_file():
        raise SystemExit(f"no trust model {path}")
    tm = TrustModel.load(path)
    thresholds = {"ok": tm.ok, "fail": tm.fail}
    held_out = _held_out(tm, Path(args.rows), thresholds, preset=args.preset)
    if not held_out:
        raise SystemExit(f"no held-out rows (val_synth.jsonl, val_real.jsonl) under {args.rows}")
    report = {"model": str(path), "thresholds": thresholds, **held_out}
    out = Path(args.rows) / "evaluation.json"
    out.write_text(json.dumps(report, indent=1, default=_json_default) + "\n")
    return report


def _summary(report: dict, prefix: str = "") -> str:
    lines = []
    for part in ("train_cv", "val_synth", "val_real", "val_all"):
        if part not in report:
            continue
        r = report[part]
        a = r["at_ok"]
        lines.append(f"{prefix}{part:10s} n {r['n']:4d} (right {r['right']}, wrong {r['wrong']})  AUROC {r['auroc']:.4f}  "
                     f"ECE {r['ece10']:.4f}  at ok: wrong accepted {a['wrong_accepted']}/{a['wrong']} "
                     f"({100 * a['wrong_accepted_share']:.1f} %), right accepted {a['right_accepted']}/{a['right']} "
                     f"({100 * a['right_accepted_share']:.1f} %)  verdicts {r['verdicts']}")
    if "fallback" in report and not prefix:
        lines.append(f"fallback (without the optional features; lambda {report['fallback']['lambda']:g}):")
        lines.append(_summary(report["fallback"], prefix="  "))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m umereg.training.trust_fit", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="register pairs and append rows to training/trust[_indoor]/<part>.jsonl")
    b.add_argument("--preset", choices=["outdoor", "indoor"], default="outdoor",
                   help="indoor: depth-fragment rows (umereg.training.trust_indoor)")
    b.add_argument("--part", choices=PARTS, required=True)
    b.add_argument("--out", default=None, help="rows folder (default: training/trust, indoor: training/trust_indoor)")
    b.add_argument("--scenes", type=int, default=40, help="indoor train: training scenes")
    b.add_argument("--pairs-per-band", type=int, default=3, help="indoor train: pairs per overlap band and scene")
    b.add_argument("--from-results", nargs="*", default=[], type=Path,
                   help="indoor val_synth / val_real: finished umereg bench runs whose rows to import")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--groups", type=int, default=12, help="train: groups of 6 pairs + 4 negatives")
    b.add_argument("--pairs", type=int, default=40, help="val_synth: pairs from the held-out lists")
    b.add_argument("--negatives", type=int, default=4,
                   help="val_synth: non-overlapping pairs per group of 8 (half far in one sequence, half across); "
                        "indoor: cross-scene negatives in all")
    b.add_argument("--cpu-budget", type=float, default=0.0, help="stop (between groups) after this many CPU s (0: none)")
    b.add_argument("--weights", default=None,
                   help="learned-coloring checkpoint to register with instead of the packaged one (re-validation)")
    rs = sub.add_parser("resignal", help="add the free-space signals to stored rows from their final transform "
                                         "(clouds regenerated, nothing registered)")
    rs.add_argument("--rows", default=str(ROWS_DIR))
    rs.add_argument("--part", default="train,val_synth,val_real", help="comma-separated parts")
    rs.add_argument("--seed", type=int, default=0, help="the seed the rows were built with")
    f = sub.add_parser("fit", help="fit the logistic regression on the rows and report")
    f.add_argument("--preset", choices=["outdoor", "indoor"], default="outdoor")
    f.add_argument("--rows", default=None, help="default: training/trust, indoor: training/trust_indoor")
    f.add_argument("--train", default="train", help="comma-separated parts to fit on (train, train_sem)")
    f.add_argument("--out", default=None, help="default: src/umereg/weights/trust_<preset>.json")
    f.add_argument("--features", default=None, help="comma-separated names of umereg.trust.FEATURES (default: all)")
    f.add_argument("--lam", type=float, default=None, help="L2 weight (default: by grouped 5-fold CV)")
    f.add_argument("--plot", default=None, help="default: docs/img/trust_reliability[_indoor].png")
    f.add_argument("--no-fallback", action="store_true",
                   help="ship no fallback model (without the optional features) for registrations lacking them")
    f.add_argument("--free-signs", action="store_true", help="do not bound the coefficients' signs (SIGNS)")
    f.add_argument("--unbalanced", action="store_true",
                   help="weigh every row the same (default: right and wrong answers weigh the same in all, i.e. "
                        "p_correct for even prior odds)")
    ev = sub.add_parser("evaluate", help="the shipped model, unchanged, on held-out rows (nothing fitted)")
    ev.add_argument("--preset", choices=["outdoor", "indoor"], default="outdoor")
    ev.add_argument("--rows", default=None)
    ev.add_argument("--model", default=None)
    args = ap.parse_args(argv)
    args.argv = argv[1:]
    indoor = getattr(args, "preset", "outdoor") == "indoor"
    from umereg.training import trust_indoor

    for attr, outdoor_default, indoor_default in (("rows", ROWS_DIR, trust_indoor.ROWS_DIR),
                                                  ("out", ROWS_DIR if args.cmd == "build" else MODEL_OUT,
                                                   trust_indoor.ROWS_DIR if args.cmd == "build" else
                                                   trust_indoor.MODEL_OUT),
                                                  ("model", MODEL_OUT, trust_indoor.MODEL_OUT),
                                                  ("plot", Path("docs/img/trust_reliability.png"),
                                                   Path("docs/img/trust_reliability_indoor.png"))):
        if hasattr(args, attr) and getattr(args, attr) is None:
            setattr(args, attr, str(indoor_default if indoor else outdoor_default))
    if args.cmd == "build" and indoor:
        log = lambda msg: print(msg, flush=True)  # noqa: E731
        budget = _Budget(args.cpu_budget)
        out = Path(args.out)
        if args.weights is not None and not Path(args.weights).is_file():
            ap.error(f"--weights: file not found: {args.weights}")
        if args.part == "train":
            trust_indoor.build_train(out, args.scenes, args.pairs_per_band, args.seed, budget, log, weights=args.weights)
        elif args.part == "val_synth":
            trust_indoor.build_val_synth(out, args.from_results, args.negatives, args.seed, budget, log,
                                         weights=args.weights)
        elif args.part == "val_real":
            trust_indoor.build_val_real(out, args.from_results, args.seed, budget, log, weights=args.weights)
        else:
            ap.error("--preset indoor builds the parts train, val_synth and val_real")
        log(f"{args.part}: done, {budget.used:.0f} CPU s")
        return 0
    if args.cmd == "build":
        log = lambda msg: print(msg, flush=True)  # noqa: E731
        budget = _Budget(args.cpu_budget)
        out = Path(args.out)
        if args.weights is not None and not Path(args.weights).is_file():
            ap.error(f"--weights: file not found: {args.weights}")
        if args.part in ("train", "train_sem"):
            build_train(out, args.groups, args.seed, budget, log, raw=args.part == "train", weights=args.weights)
        elif args.part == "val_synth":
            build_val_synth(out, args.pairs, args.seed, budget, log, negatives=args.negatives, weights=args.weights)
        else:
            build_val_real(out, args.seed, budget, log, weights=args.weights)
        log(f"{args.part}: done, {budget.used:.0f} CPU s")
        return 0
    if args.cmd == "resignal":
        summary = resignal(Path(args.rows), args.part.split(","), lambda msg: print(msg, flush=True), args.seed)
        return 0 if all(not v["off"] and not v["not_regenerated"] for v in summary.values()) else 1
    if args.cmd == "evaluate":
        report = evaluate_command(args)
        print(f"{report['model']} (ok {report['thresholds']['ok']}, fail {report['thresholds']['fail']}) on {args.rows}:")
        print(_summary(report))
        return 0
    report = fit_command(args)
    print(_summary(report))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
