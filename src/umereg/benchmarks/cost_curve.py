"""Accuracy against cost of the keypoint / hypothesis / precision settings, measured.

    python -m umereg.benchmarks.cost_curve --out runs/cost_curve --yaw-trials 2 \
        --keypoints 2000 3000 5000 7000 10000 --hypotheses 500 1000 2500 --precision fp32 bf16

Problems: the real KITTI pairs of ``../shared/data/kitti`` as given and with random yaws
in [30, 180] deg on the source (the protocol of ``umereg bench-kitti-pairs``, same
seed). Each cloud is prepared once with the largest keypoint count; a setting with fewer
keypoints uses :meth:`PreparedCloud.with_keypoints`, which is exactly what preparing with
that count would give (the keypoints are a prefix of one seeded draw). The preparation's
descriptor time is scaled linearly to the setting's keypoint count (the descriptors of a
keypoint do not depend on the others); every other time is measured per setting.
Writes ``rows.jsonl`` (one row per problem and setting) and ``summary.json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np


def _problems(root: Path, yaw_trials: int, limit: int = 0):
    from umereg.datasets.kitti import read_pairs_table
    from umereg.geometry import invert_T, make_T, rotation_z

    rng = np.random.default_rng(2024)
    pairs = read_pairs_table(root / "pairs.txt")
    if limit:
        pairs = pairs[:limit]
    for seq, src, tgt, T_gt in pairs:
        for trial in range(1 + yaw_trials):
            yaw = 0.0 if trial == 0 else float(rng.uniform(30, 180) * rng.choice([-1, 1]))
            R_yaw = make_T(rotation_z(yaw), np.zeros(3))
            yield seq, src, tgt, yaw, R_yaw, T_gt @ invert_T(R_yaw)


def main(argv: list[str] | None = None) -> int:
    from umereg.cli.app import parse_overrides
    from umereg.config import preset
    from umereg.geometry import transform_points
    from umereg.io import read_points
    from umereg.metrics import NORMAL_PRECISION, registration_errors, registration_recall
    from umereg.pipeline import Registrar

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[3].parent / "shared/data/kitti")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--yaw-trials", type=int, default=2)
    ap.add_argument("--limit", type=int, default=0, help="first N pairs only")
    ap.add_argument("--keypoints", type=int, nargs="+", default=[2000, 3000, 5000, 7000, 10000])
    ap.add_argument("--hypotheses", type=int, nargs="+", default=[500, 1000, 2500])
    ap.add_argument("--precision", nargs="+", default=["fp32", "bf16"])
    ap.add_argument("--set", nargs="*", default=[], help="overrides key=value applied to every setting")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    base = preset("outdoor").with_overrides(**parse_overrides(a.set))
    n_max = max(a.keypoints)
    prep_reg = Registrar(base.with_overrides(n_keypoints=n_max))
    settings = list(itertools.product(sorted(a.keypoints), sorted(a.hypotheses), a.precision))
    regs = {s: Registrar(base.with_overrides(n_keypoints=s[0], n_hypotheses=s[1],
                                             **{"matching.precision": s[2]}), coloring=prep_reg.colorings)
            for s in settings}
    scans: dict[str, np.ndarray] = {}
    targets = {}
    sel_target_cpu: dict[str, float] = {}
    rows = []
    t_all = time.time()
    with open(a.out / "rows.jsonl", "w") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for seq, src, tgt, yaw, R_yaw, T in _problems(a.root, a.yaw_trials, a.limit):
            for f in (src, tgt):
                if f not in scans:
                    scans[f] = read_points(a.root / f"sequences/{seq}/velodyne/{f}.bin")
            # the lazily built selection sides are made here and counted as preparation (a
            # target shared by several problems is charged in full to each, like the rest)
            if tgt not in targets:
                targets[tgt] = prep_reg.prepare(scans[tgt], tgt, role="target")
                c0 = time.process_time()
                targets[tgt].selection_target()
                sel_target_cpu[tgt] = time.process_time() - c0
            source = prep_reg.prepare(transform_points(R_yaw, scans[src]), src, role="source")
            target = targets[tgt]
            c0 = time.process_time()
            source.selection_source()
            sel_cpu = time.process_time() - c0 + sel_target_cpu[tgt]
            for s in settings:
                r = regs[s].register(source.with_keypoints(s[0]), target.with_keypoints(s[0]))
                rre, rte = registration_errors(r.T_target_source, T)
                rre_c, rte_c = registration_errors(r.T_target_source_coarse, T)
                prep_cpu = sel_cpu
                for c in (source, target):
                    for k, v in c.cpu_times.items():
                        prep_cpu += v * (s[0] / n_max if k == "descriptors" else 1.0)
                pair_cpu = sum(r.info["cpu_times"].values())
                row = dict(src=src, tgt=tgt, yaw=yaw, n_keypoints=s[0], n_hypotheses=s[1], precision=s[2],
                           rre=float(rre), rte=float(rte), rre_coarse=float(rre_c), rte_coarse=float(rte_c),
                           confidence=r.confidence, pair_cpu_s=pair_cpu, prep_cpu_s=prep_cpu,
                           pair_cpu_stages=r.info["cpu_times"])
                rows.append(row)
                fh.write(json.dumps(row) + "\n")
                fh.flush()
            print(f"{src}->{tgt} yaw {yaw:7.1f} done ({time.time() - t_all:.0f} s)", flush=True)
    summary = []
    for s in settings:
        sel = [r for r in rows if (r["n_keypoints"], r["n_hypotheses"], r["precision"]) == s]
        rre = np.array([r["rre"] for r in sel])
        rte = np.array([r["rte"] for r in sel])
        rre_c = np.array([r["rre_coarse"] for r in sel])
        rte_c = np.array([r["rte_coarse"] for r in sel])
        summary.append(dict(
            n_keypoints=s[0], n_hypotheses=s[1], precision=s[2], n_problems=len(sel),
            rr_normal=registration_recall(rre, rte, *NORMAL_PRECISION),
            rr_normal_coarse=registration_recall(rre_c, rte_c, *NORMAL_PRECISION),
            median_pair_cpu_s=float(np.median([r["pair_cpu_s"] for r in sel])),
            median_total_cpu_s=float(np.median([r["pair_cpu_s"] + r["prep_cpu_s"] for r in sel])),
        ))
    (a.out / "summary.json").write_text(json.dumps({"command": " ".join(sys.argv), "settings": summary}, indent=2))
    print("| keypoints | hypotheses | precision | RR normal | RR before ICP | CPU s / pair (prepared) | CPU s / pair (all) |")
    print("|---|---|---|---|---|---|---|")
    for r in summary:
        print(f"| {r['n_keypoints']} | {r['n_hypotheses']} | {r['precision']} | {100 * r['rr_normal']:.1f} % | "
              f"{100 * r['rr_normal_coarse']:.1f} % | {r['median_pair_cpu_s']:.2f} | {r['median_total_cpu_s']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
