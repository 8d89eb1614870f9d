#!/usr/bin/env python
"""Usage: python scripts/rerefine_bench.py BENCHMARK RUN_DIR

Re-run only ICP (default config: all stages at 0.3 m) from each stored coarse answer of a
`umereg bench` synthetic run, exactly as the pipeline refines (local frames at the SEM
means), and write RUN_DIR/rerefined_factor1.json with the RR before and after. Used once
(2026-12-18) when refinement.coarse_voxel_factor went back to 1 after the lists had been run
with 2: the coarse answers do not depend on it, so only ICP had to be redone. Checked on the
pair that changed against a full registration (same RRE / RTE to 1e-3)."""
import json
import sys
from pathlib import Path

import numpy as np

from umereg.benchmarks.synthetic import open_synthetic
from umereg.config import preset
from umereg.geometry import translation_T
from umereg.metrics import NORMAL_PRECISION, STRICT_PRECISION, registration_errors
from umereg.pipeline import Registrar
from umereg.refinement import refine_prepared

bench, run = sys.argv[1], Path(sys.argv[2])
cfg = preset("outdoor").with_overrides(n_threads=1)
reg = Registrar(cfg)
pairs = {p.id: p for p in open_synthetic(bench)}
rows = [json.loads(line) for line in open(run / "results.jsonl")]
out = []
for r in rows:
    p = pairs[r["id"]]
    # the pipeline's own per-cloud preparation: its local frame (origin) and ICP cloud
    src = reg.prepare(p.load_source(), "source", role="source")
    tgt = reg.prepare(p.load_target(), "target", role="target")
    T_coarse = np.asarray(r["T_coarse"], float)
    T_local = refine_prepared(src.icp, tgt.icp, translation_T(-tgt.origin) @ T_coarse @ translation_T(src.origin),
                              cfg.refinement, 1)
    T = translation_T(tgt.origin) @ T_local @ translation_T(-src.origin)
    rre, rte = registration_errors(T, np.asarray(r["T_gt"], float))
    out.append({"id": r["id"], "rre": float(rre), "rte": float(rte), "rre_before": r["rre_deg"], "rte_before": r["rte_m"]})


def within(rre: float, rte: float, precision: tuple[float, float]) -> bool:
    return rre <= precision[0] and rte <= precision[1]


n = len(out)
summary = {"bench": bench, "run": str(run), "n": n,
           "rr_normal": sum(within(o["rre"], o["rte"], NORMAL_PRECISION) for o in out) / n,
           "rr_strict": sum(within(o["rre"], o["rte"], STRICT_PRECISION) for o in out) / n,
           "rr_normal_factor2": sum(within(o["rre_before"], o["rte_before"], NORMAL_PRECISION) for o in out) / n,
           "changed": [o for o in out if within(o["rre"], o["rte"], NORMAL_PRECISION)
                       != within(o["rre_before"], o["rte_before"], NORMAL_PRECISION)]}
(run / "rerefined_factor1.json").write_text(json.dumps({"summary": summary, "rows": out}, indent=1))
print(json.dumps({k: v for k, v in summary.items()}, default=str))
