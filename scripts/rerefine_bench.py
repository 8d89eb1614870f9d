#!/usr/bin/env python
"""Usage: python scripts/rerefine_bench.py BENCHMARK RUN_DIR

Re-run only ICP (default config: all stages at 0.3 m) from each stored coarse answer of a
`umereg bench` synthetic run, exactly as the pipeline refines (local frames at the SEM
means), and write RUN_DIR/rerefined_factor1.json with the RR before and after. Used once
(2026-12-18) when refinement.coarse_voxel_factor went back to 1 after the lists had been run
with 2: the coarse answers do not depend on it, so only ICP had to be redone. Checked on the
pair that changed against a full registration (same RRE / RTE to 1e-3)."""
import json, sys, numpy as np
from pathlib import Path
from umereg.benchmarks.synthetic import open_synthetic
from umereg.config import preset
import umereg.pipeline as P
from umereg.refinement import prepare_icp, refine_prepared
from umereg.geometry import translation_T
from umereg.metrics import registration_errors

bench, run = sys.argv[1], Path(sys.argv[2])
cfg = preset("outdoor").with_overrides(n_threads=1)
reg = P.Registrar(cfg)
pairs = {p.id: p for p in open_synthetic(bench)}
rows = [json.loads(l) for l in open(run / "results.jsonl")]
out = []
for r in rows:
    p = pairs[r["id"]]
    s_raw, t_raw = np.asarray(p.load_source(), float)[:, :3], np.asarray(p.load_target(), float)[:, :3]
    _, so = reg._equalize(s_raw, "source", P._Timer())
    _, to = reg._equalize(t_raw, "target", P._Timer())
    si = prepare_icp(s_raw - so, cfg.refinement.voxel_size, 1)
    ti = prepare_icp(t_raw - to, cfg.refinement.voxel_size, 1)
    Tc = np.asarray(r["T_coarse"], float)
    T_local = refine_prepared(si, ti, translation_T(-to) @ Tc @ translation_T(so), cfg.refinement, 1)
    T = translation_T(to) @ T_local @ translation_T(-so)
    rre, rte = registration_errors(T, np.asarray(r["T_gt"], float))
    out.append({"id": r["id"], "rre": float(rre), "rte": float(rte), "rre_before": r["rre_deg"], "rte_before": r["rte_m"]})
ok = lambda a, b, ra, ta: a <= ra and b <= ta
n = len(out)
summary = {"bench": bench, "run": str(run), "n": n,
           "rr_normal": sum(ok(o["rre"], o["rte"], 1.5, 0.6) for o in out) / n,
           "rr_strict": sum(ok(o["rre"], o["rte"], 1.0, 0.1) for o in out) / n,
           "rr_normal_factor2": sum(ok(o["rre_before"], o["rte_before"], 1.5, 0.6) for o in out) / n,
           "changed": [o for o in out if ok(o["rre"], o["rte"], 1.5, 0.6) != ok(o["rre_before"], o["rte_before"], 1.5, 0.6)]}
(run / "rerefined_factor1.json").write_text(json.dumps({"summary": summary, "rows": out}, indent=1))
print(json.dumps({k: v for k, v in summary.items()}, default=str))
