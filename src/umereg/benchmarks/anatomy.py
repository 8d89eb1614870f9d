"""Failure anatomy: why a pair fails, stage by stage (issue: hard pairs).

    python -m umereg.benchmarks.anatomy --lists kitti rotkitti lokitti --out runs/anatomy [--every 1]
    python -m umereg.benchmarks.anatomy --lists indoor:3DMatch indoor:3DLoMatch --out runs/anatomy_indoor \
        [--indoor-root runs/indoor_lists] [--coloring learned --weights W]

The indoor lists are the held-out synthetic 3DMatch / 3DLoMatch-style ones of
``umereg make-benchmark --dataset indoor``; with them the ``indoor`` preset runs, every length
below is scaled by its voxel (2.5 cm / 0.3 m = 1/12) and a pair is right at RMSE < 0.2 m
(3DMatch's criterion) instead of the outdoor "normal" precision (1.5 deg, 0.6 m).

For every pair of the synthetic lists (held-out worlds) it registers with diagnostics and
records, against the ground truth:

* ``n_correct``: hypotheses within (5 deg, 2 m) of the truth, and the best hypothesis' errors;
* ``coarse_rank``: the PC-FCHT coarse-score rank of the best-ranked correct hypothesis
  (0 = it won), and whether it reached the exact re-scoring (``refine_top``);
* coarse right (5 deg, 2 m) but refined wrong (outside normal precision);
* the overlap (share of source SEM points with a target SEM point within 0.6 m under GT)
  and how many source keypoints fall in it;
* the oracle: source keypoints in the overlap paired with target descriptors taken at the
  GT-transformed keypoints - the share of their RTUME hypotheses within (5 deg, 2 m), i.e.
  the coloring's quality without matching; and the share of the actual matches whose
  target keypoint lies within 2 m of the GT position (matching precision); the oracle's
  shares within the looser boxes of ``NEAR`` and its median errors (how precise one
  correctly matched local descriptor's hypothesis is);
* the basin: over every pass, the hypotheses within (10 deg, 4 m) and (20 deg, 8 m) of the
  truth, the coarse rank (within its pass) of the best-ranked one, and whether the
  pipeline's ICP started from it lands within normal precision (``near_icp_ok``): a
  failure with ``near_icp_ok`` and no correct hypothesis is one that refining more than
  the winner before choosing could fix.

Each failing pair (not within normal precision) gets one class, first that applies:
``refinement`` (coarse right, refined wrong), ``selection`` (a correct hypothesis
existed), ``overlap`` (< 30 source keypoints in the overlap), ``coloring`` (oracle share
< 2 %: the features cannot tell the places apart even at the right keypoints),
``matching`` (the oracle works but the d_pF matches do not find it).
Writes ``rows.jsonl`` and ``summary.json`` (failure class x count per list).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CORRECT = (5.0, 2.0)
NEAR = ((10.0, 4.0), (20.0, 8.0))  # looser boxes: hypotheses in ICP's basin, not yet right
OVERLAP_RADIUS = 0.6
CLASSES = ("refinement", "selection", "overlap", "coloring", "matching")
RMSE_MAX = 0.2  # m: 3DMatch's registration-recall criterion (indoor)


@dataclass(frozen=True)
class Criteria:
    """What "correct", "near", "in the overlap" and "registered" mean for one kind of data."""

    correct: tuple[float, float] = CORRECT  # (deg, m) a hypothesis within this box is correct
    near: tuple[tuple[float, float], ...] = NEAR
    overlap_radius: float = OVERLAP_RADIUS  # m
    rmse_max: float | None = None  # m; None: registered = within the normal precision

    @classmethod
    def for_preset(cls, name: str) -> "Criteria":
        """Outdoor as above; indoor / object lengths scaled by the preset's voxel / 0.3 m and
        judged by RMSE < 0.2 m (indoor) or < 0.2 m scaled (object)."""
        if name == "outdoor":
            return cls()
        from umereg.config import preset

        s = preset(name).sem.voxel_size / 0.3
        indoor_scale = 0.025 / 0.3  # the 0.2 m RMSE bar belongs to indoor's 2.5 cm voxel
        return cls(correct=(CORRECT[0], CORRECT[1] * s), near=tuple((a, b * s) for a, b in NEAR),
                   overlap_radius=OVERLAP_RADIUS * s, rmse_max=RMSE_MAX * s / indoor_scale)

    def registered(self, T_est: np.ndarray, T_gt: np.ndarray, source: np.ndarray) -> bool:
        """Whether ``T_est`` counts as right against ``T_gt`` (``source``: the source points)."""
        from umereg.metrics import NORMAL_PRECISION, registration_errors, rmse_against_truth

        if self.rmse_max is None:
            rre, rte_ = registration_errors(T_est, T_gt)
            return bool(rre <= NORMAL_PRECISION[0] and rte_ <= NORMAL_PRECISION[1])
        return rmse_against_truth(T_est, T_gt, source) < self.rmse_max


def analyse(reg, source: np.ndarray, target: np.ndarray, T_gt: np.ndarray, seed: int = 0,
            criteria: Criteria = Criteria()) -> dict:
    """Register one pair with diagnostics and take it apart (see the module docstring)."""
    CORRECT, NEAR, OVERLAP_RADIUS = criteria.correct, criteria.near, criteria.overlap_radius
    from umereg.estimation import rtume
    from umereg.geometry import KDTree, make_T, transform_points, translation_T
    from umereg.refinement import refine_prepared
    from umereg.metrics import registration_errors, rmse_against_truth, rre_deg, rte
    from umereg.ume.descriptors import local_ume

    res = reg.register(source, target, diagnostics=True)
    d = res.diagnostics
    src, tgt = d["source"], d["target"]
    T_loc = translation_T(-tgt.origin) @ T_gt @ translation_T(src.origin)  # GT between the local frames
    R_gt, t_gt = T_loc[:3, :3], T_loc[:3, 3]
    e_r = rre_deg(d["R"], R_gt[None])
    e_t = rte(d["t"], t_gt[None])
    correct = (e_r <= CORRECT[0]) & (e_t <= CORRECT[1])
    order = np.argsort(-d["scores"], kind="stable")  # the coarse ranking (fine scores on the refined)
    rank_of = np.empty(len(order), np.int64)
    rank_of[order] = np.arange(len(order))
    best_correct_rank = int(rank_of[correct].min()) if correct.any() else None
    rre_f, rte_f = registration_errors(res.T_target_source, T_gt)
    rre_c, rte_c = registration_errors(res.T_target_source_coarse, T_gt)
    source = np.asarray(source, dtype=np.float64)
    ok = criteria.registered(res.T_target_source, T_gt, source)
    coarse_ok = bool(rre_c <= CORRECT[0] and rte_c <= CORRECT[1])

    # overlap and keypoints in it
    moved = transform_points(T_loc, src.points)
    dist, _ = KDTree(tgt.points).nearest(moved)
    overlap = float(np.mean(dist <= OVERLAP_RADIUS))
    kp_moved = transform_points(T_loc, src.keypoints)
    kd, _ = KDTree(tgt.points).nearest(kp_moved)
    in_overlap = kd <= OVERLAP_RADIUS
    # oracle: target descriptors at the GT positions of the overlap keypoints
    cfg = reg.config.descriptor
    oracle_share = None
    oracle_near = [None] * len(NEAR)
    oracle_median = [None, None]
    n_oracle = 0
    if in_overlap.any():
        H_t, ok_t = local_ume(tgt.points, tgt.features, kp_moved[in_overlap], radius=cfg.radius, max_nn=cfg.max_nn,
                              min_nn=cfg.min_nn, rank_tol=cfg.rank_tol, seed=seed)
        H_s = src.descriptors[in_overlap]
        sel = ok_t
        n_oracle = int(sel.sum())
        if n_oracle:
            R_o, t_o = rtume(H_s[sel], H_t[sel], src.keypoints[in_overlap][sel], kp_moved[in_overlap][sel])
            er_o, et_o = rre_deg(R_o, R_gt[None]), rte(t_o, t_gt[None])
            oracle_share = float(np.mean((er_o <= CORRECT[0]) & (et_o <= CORRECT[1])))
            oracle_near = [float(np.mean((er_o <= a) & (et_o <= b))) for a, b in NEAR]
            oracle_median = [float(np.median(er_o)), float(np.median(et_o))]
    # the basin: near hypotheses of every pass, the best-ranked one, ICP from it
    n_near = [0] * len(NEAR)
    near_rank, near_pass, near_icp_ok = None, None, None
    for k, p in enumerate(d["passes"]):
        e_rp, e_tp = rre_deg(p["R"], R_gt[None]), rte(p["t"], t_gt[None])
        for b, (a_deg, a_m) in enumerate(NEAR):
            n_near[b] += int(((e_rp <= a_deg) & (e_tp <= a_m)).sum())
        loosest = np.flatnonzero((e_rp <= NEAR[-1][0]) & (e_tp <= NEAR[-1][1]))
        if len(loosest):
            coarse = p["chosen"].coarse
            rank_p = np.empty(len(coarse), np.int64)
            rank_p[np.argsort(-coarse, kind="stable")] = np.arange(len(coarse))
            j = int(loosest[np.argmin(rank_p[loosest])])
            if near_rank is None or rank_p[j] < near_rank:
                near_rank, near_pass, near_j = int(rank_p[j]), k + 1, j
    if near_rank is not None:
        p = d["passes"][near_pass - 1]
        T_n = refine_prepared(src.icp, tgt.icp, make_T(p["R"][near_j], p["t"][near_j]), reg.config.refinement,
                              max(1, reg.config.n_threads))
        near_icp_ok = criteria.registered(translation_T(tgt.origin) @ T_n @ translation_T(-src.origin), T_gt, source)
    # matching precision: target keypoint of the match near the GT position of the source keypoint
    gt_pos = kp_moved[d["match_source"]]
    match_prec = float(np.mean(np.linalg.norm(tgt.keypoints[d["match_target"]] - gt_pos, axis=1) <= CORRECT[1]))

    cls = None
    if not ok:
        if coarse_ok:
            cls = "refinement"
        elif correct.any():
            cls = "selection"
        elif int(in_overlap.sum()) < 30:
            cls = "overlap"
        elif oracle_share is None or oracle_share < 0.02:
            cls = "coloring"
        else:
            cls = "matching"
    return {
        "ok": ok, "class": cls, "rre": float(rre_f), "rte": float(rte_f), "rre_coarse": float(rre_c),
        "rte_coarse": float(rte_c), "coarse_ok": coarse_ok,
        "rmse": rmse_against_truth(res.T_target_source, T_gt, source),
        "n_hypotheses": int(len(correct)), "n_correct": int(correct.sum()),
        "best_hyp_rre": float(e_r[np.argmin(e_r / CORRECT[0] + e_t / CORRECT[1])]),
        "best_hyp_rte": float(e_t[np.argmin(e_r / CORRECT[0] + e_t / CORRECT[1])]),
        "best_correct_rank": best_correct_rank,
        "best_correct_refined": bool(correct[d["refined"]].any()),
        "overlap": overlap, "n_keypoints": int(len(src.keypoints)), "keypoints_in_overlap": int(in_overlap.sum()),
        "oracle_share": oracle_share, "n_oracle": n_oracle, "match_precision": match_prec,
        "oracle_near": oracle_near, "oracle_median_rre_rte": oracle_median,
        "n_near": n_near, "near_rank": near_rank, "near_pass": near_pass, "near_icp_ok": near_icp_ok,
        "confidence": float(res.confidence), "score": float(res.score), "fitness": float(res.fitness),
    }


def summarise(rows: list[dict]) -> dict:
    out = {}
    for name in sorted({r["list"] for r in rows}):
        sel = [r for r in rows if r["list"] == name]
        fails = [r for r in sel if not r["ok"]]
        out[name] = {
            "n_pairs": len(sel), "n_ok": len(sel) - len(fails),
            "rr_normal": (len(sel) - len(fails)) / max(1, len(sel)),
            "classes": {c: sum(r["class"] == c for r in fails) for c in CLASSES},
            "median_oracle_share": float(np.median([r["oracle_share"] or 0.0 for r in sel])),
            "median_oracle_share_failures": float(np.median([r["oracle_share"] or 0.0 for r in fails])) if fails else None,
            "median_match_precision": float(np.median([r["match_precision"] for r in sel])),
            "median_overlap_failures": float(np.median([r["overlap"] for r in fails])) if fails else None,
            "median_overlap_ok": float(np.median([r["overlap"] for r in sel if r["ok"]])) if len(fails) < len(sel) else None,
            # failures whose pipeline ICP from the best-ranked near hypothesis lands right, and those ranks
            "failures_near_icp_ok": sum(bool(r.get("near_icp_ok")) for r in fails),
            "near_ranks_failures": sorted(r["near_rank"] for r in fails if r.get("near_icp_ok")),
        }
    return out


def markdown(summary: dict) -> str:
    lines = ["| list | pairs | RR (normal; indoor: RMSE < 0.2 m) | " + " | ".join(CLASSES) + " | oracle share (median, all / failed) | match precision "
             "| failures ICP fixes from a near hypothesis (its coarse ranks) |",
             "|---|---|---|" + "---|" * len(CLASSES) + "---|---|---|"]
    for name, s in summary.items():
        fo = s["median_oracle_share_failures"]
        lines.append(f"| {name} | {s['n_pairs']} | {100 * s['rr_normal']:.1f} % | "
                     + " | ".join(str(s["classes"][c]) for c in CLASSES)
                     + f" | {100 * s['median_oracle_share']:.1f} % / {'-' if fo is None else f'{100 * fo:.1f} %'}"
                     + f" | {100 * s['median_match_precision']:.1f} % | {s.get('failures_near_icp_ok', '-')}"
                     + f" ({', '.join(map(str, s.get('near_ranks_failures', [])))}) |")
    return "\n".join(lines)


def _rows(folder: Path) -> list[dict]:
    return [json.loads(x) for x in (Path(folder) / "rows.jsonl").read_text().splitlines() if x.strip()]


def compare_markdown(before: Path, after: Path) -> str:
    """Before/after tables on the pairs both runs hold: failure classes per list, RR by
    distance bin and by overlap bin."""
    b = {(r["list"], r["id"]): r for r in _rows(before)}
    a = {(r["list"], r["id"]): r for r in _rows(after)}
    keys = sorted(set(b) & set(a))
    out = ["| list | pairs | RR normal before → after | " + " | ".join(f"{c} before → after" for c in CLASSES) + " |",
           "|---|---|---|" + "---|" * len(CLASSES)]
    for name in sorted({k[0] for k in keys}):
        ks = [k for k in keys if k[0] == name]
        rb = sum(b[k]["ok"] for k in ks) / len(ks)
        ra = sum(a[k]["ok"] for k in ks) / len(ks)
        cells = [f"{sum(b[k]['class'] == c for k in ks)} → {sum(a[k]['class'] == c for k in ks)}" for c in CLASSES]
        out.append(f"| {name} | {len(ks)} | {100 * rb:.1f} → {100 * ra:.1f} % | " + " | ".join(cells) + " |")

    def binned(field: str, edges: list[float], unit: str) -> list[str]:
        lines = [f"| {field} bin | pairs | RR normal before | RR normal after |", "|---|---|---|---|"]
        for lo, hi in zip(edges[:-1], edges[1:]):
            ks = [k for k in keys if b[k].get(field) is not None and lo <= b[k][field] < hi]
            if not ks:
                continue
            lines.append(f"| {lo:g}–{hi:g} {unit} | {len(ks)} | {100 * np.mean([b[k]['ok'] for k in ks]):.1f} % | "
                         f"{100 * np.mean([a[k]['ok'] for k in ks]):.1f} % |")
        return lines

    out += ["", *binned("distance_m", [0, 10, 20, 30, 40, 50, 80], "m"), "",
            *binned("overlap", [0, 0.2, 0.3, 0.5, 0.7, 1.01], "")]
    return "\n".join(out)


def _open_list(name: str, indoor_root: Path | None):
    """A synthetic outdoor list by name, or ``indoor:3DMatch`` / ``indoor:3DLoMatch``."""
    if name.startswith("indoor:"):
        from umereg.benchmarks.synthetic import default_cache_dir
        from umereg.datasets.threedmatch import load_3dmatch

        root = indoor_root or default_cache_dir("indoor_lists_v1")
        if not (root / "lists.json").is_file():
            raise SystemExit(f"no indoor lists in {root}: build them with umereg make-benchmark --dataset indoor"
                             + ("" if indoor_root is None else f" --root {root}"))
        return load_3dmatch(root, root, benchmark=name.split(":", 1)[1])
    from umereg.benchmarks.synthetic import open_synthetic

    return open_synthetic(name)


def main(argv: list[str] | None = None) -> int:
    from umereg.cli.app import parse_overrides
    from umereg.config import preset
    from umereg.pipeline import Registrar

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lists", nargs="+", default=["kitti", "rotkitti", "lokitti"],
                    help="synthetic outdoor lists (kitti rotkitti lokitti) or indoor:3DMatch indoor:3DLoMatch")
    ap.add_argument("--indoor-root", type=Path, help="where the indoor lists are (default: make-benchmark's cache)")
    ap.add_argument("--preset", choices=["outdoor", "indoor", "object"],
                    help="default: indoor for indoor lists, else outdoor; also sets the criteria")
    ap.add_argument("--coloring", choices=["auto", "geometric", "learned"])
    ap.add_argument("--weights", type=Path, help="learned coloring weights (.pt)")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--every", type=int, default=1, help="every k-th pair of each list")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides key=value")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"),
                    help="print before/after tables of two finished runs (no registration)")
    a = ap.parse_args(argv)
    if a.compare:
        missing = [str(f) for f in a.compare if not (f / "rows.jsonl").is_file()]
        if missing:
            ap.error(f"--compare needs two finished runs (folders with rows.jsonl); not one: {', '.join(missing)}")
        print(compare_markdown(*a.compare))
        return 0
    if a.out is None:
        ap.error("--out is required")
    if a.weights is not None and not a.weights.is_file():
        ap.error(f"weights file not found: {a.weights}")
    indoor = [n.startswith("indoor:") for n in a.lists]
    if any(indoor) and not all(indoor):
        ap.error("indoor and outdoor lists need different presets: run them separately")
    preset_name = a.preset or ("indoor" if all(indoor) else "outdoor")
    over = parse_overrides(a.set)
    if a.coloring:
        over["coloring.kind"] = a.coloring
    if a.weights is not None:
        over["coloring.weights"] = str(a.weights)
    lists = [_open_list(n, a.indoor_root) for n in a.lists]
    a.out.mkdir(parents=True, exist_ok=True)
    cfg = preset(preset_name).with_overrides(**over)
    cfg.save(a.out / "config.json")
    criteria = Criteria.for_preset(preset_name)
    reg = Registrar(cfg)
    rows_path = a.out / "rows.jsonl"
    done = set()
    rows = []
    if rows_path.is_file():  # resume
        for line in rows_path.read_text().splitlines():
            r = json.loads(line)
            rows.append(r)
            done.add((r["list"], r["id"]))
    t0 = time.time()
    with open(rows_path, "a") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, pl in zip(a.lists, lists):
            for i, pair in enumerate(pl):
                if i % a.every or (name, pair.id) in done:
                    continue
                s, t = pair.load()
                row = {"list": name, "id": pair.id, "distance_m": pair.metadata.get("distance_m"),
                       "rotation_deg": pair.metadata.get("rotation_deg"), "overlap_list": pair.metadata.get("overlap"),
                       **analyse(reg, s, t, pair.T_target_source, criteria=criteria)}
                rows.append(row)
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                print(f"{name} {pair.id}: {'ok' if row['ok'] else row['class']}, correct hyps {row['n_correct']}, "
                      f"oracle {row['oracle_share']}, overlap {row['overlap']:.2f} ({time.time() - t0:.0f} s)", flush=True)
    summary = summarise(rows)
    (a.out / "summary.json").write_text(json.dumps({"command": " ".join(sys.argv), "criteria": criteria.__dict__,
                                                    "lists": summary}, indent=2))
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
