"""Study behind docs/failures.md "Refine the top 10, reject free-space violators" (2026-12-22).

Not a pipeline stage yet: the next step turns its best rule into one (behind a config
field), validates it on every list, and deletes this script.

    python scripts/study_refine_freespace.py run LIST EVERY WEIGHTS|- OUT.jsonl
    python scripts/study_refine_freespace.py rules OUT.jsonl [...]

``run`` registers every EVERY-th pair of the synthetic LIST with the shipped defaults
(``WEIGHTS``: a weights file, ``-`` for the packaged ones; one thread) and diagnostics; for
each pass it takes the 10 best hypotheses by the coarse score, refines each with a cheap
wide ICP (source voxelised at 1.2 m, 3.0 then 1.5 m correspondences, 10 iterations each),
scores them exactly (PC-FCHT, the pass's fine points) and computes their free-space
violations (``umereg.freespace``) and errors. It writes one row per pair: the pipeline's
errors, ``A`` (the refined exact-score winner of the pipeline's answer pass, then the
pipeline's ICP) and ``B`` (the same over all passes), and every candidate.
``rules`` compares choices offline: the best exact score among the candidates whose
violation (one way or both ways) is at most tau and whose sensors' up axes stay within 30
deg, else the pipeline's answer. A candidate counts as right when the cheap ICP left it
within (3 deg, 1.5 m) (the pipeline's 1.5 / 0.6 / 0.2 m ICP converges from there).
"""

import json
import math
import sys
import time
import warnings
import numpy as np
import small_gicp
warnings.simplefilter("ignore")
from umereg.benchmarks.synthetic import open_synthetic
from umereg.config import preset
from umereg.geometry import make_T, translation_T
from umereg.metrics import registration_errors
from umereg.pipeline import Registrar
from umereg.refinement import refine_prepared
from umereg.freespace import free_space


def run(name: str, every: int, weights: str, out_path: str) -> None:
    over = {"n_threads": 1}
    if weights != "-":
        over["coloring.weights"] = weights
    cfg = preset("outdoor").with_overrides(**over)
    reg = Registrar(cfg)
    out = open(out_path, "a")
    for i, pair in enumerate(open_synthetic(name)):
        if i % every:
            continue
        t0 = time.time()
        s, t = pair.load()
        res = reg.register(s, t, diagnostics=True)
        d = res.diagnostics; src, tgt = d["source"], d["target"]
        compose = lambda T: translation_T(tgt.origin) @ T @ translation_T(-src.origin)
        moving = src.icp.coarser(1.2)
        per_pass = []
        cands = []
        for k, p in enumerate(d["passes"]):
            top = np.argsort(-p["chosen"].coarse, kind="stable")[:10]
            Rs, ts = [], []
            for j in top:
                T = make_T(p["R"][j], p["t"][j])
                for dist in (3.0, 1.5):
                    r = small_gicp.align(tgt.icp.cloud, moving, tgt.icp.tree, T, registration_type="ICP",
                                         max_correspondence_distance=dist, max_iterations=10, num_threads=1)
                    Tn = np.asarray(r.T_target_source)
                    if np.all(np.isfinite(Tn)):
                        T = Tn
                Rs.append(T[:3, :3]); ts.append(T[:3, 3])
            Rs, ts = np.array(Rs), np.array(ts)
            sc = p["scorer"].score(Rs, ts, p["scorer"].config.fine_points)
            b = int(np.argmax(sc))
            per_pass.append((float(sc[b]), make_T(Rs[b], ts[b])))
            for c in range(len(top)):
                Tc = make_T(Rs[c], ts[c])
                fs = free_space(src.icp.points, tgt.icp.points, Tc, -src.origin, -tgt.origin, cfg.refinement.max_correspondence)
                e = registration_errors(compose(Tc), pair.T_target_source)
                cands.append({"pass": k + 1, "rank": c, "exact": float(sc[c]), "fsv": fs["freespace_violation"],
                              "fsv_rev": fs["freespace_violation_reverse"], "tilt": fs["tilt_deg"], "rre": float(e[0]), "rte": float(e[1])})
        ans = res.info["answer_pass"] - 1
        errs = {}
        for v, (score, T) in {"A": per_pass[ans], "B": max(per_pass, key=lambda x: x[0])}.items():
            Tf = refine_prepared(src.icp, tgt.icp, T, cfg.refinement, 1)
            e = registration_errors(compose(Tf), pair.T_target_source)
            errs[v] = [float(e[0]), float(e[1])]
        e0 = registration_errors(res.T_target_source, pair.T_target_source)
        row = {"id": pair.id, "pipe": [float(e0[0]), float(e0[1])], **errs, "passes": len(d["passes"]), "answer_pass": res.info["answer_pass"], "cands": cands, "s": time.time() - t0}
        out.write(json.dumps(row) + "\n"); out.flush()
        ok = lambda e: e[0] <= 1.5 and e[1] <= 0.6
        print(pair.id, "pipe", int(ok(row["pipe"])), "A", int(ok(row["A"])), "B", int(ok(row["B"])), f"{row['s']:.0f}s", flush=True)


def rules(paths: list[str]) -> None:
    ok = lambda e: e[0] <= 1.5 and e[1] <= 0.6  # noqa: E731
    right = lambda c: c["rre"] <= 3 and c["rte"] <= 1.5  # noqa: E731
    for f in paths:
        rows = [json.loads(line) for line in open(f)]
        print(f, len(rows), "pipeline", sum(ok(r["pipe"]) for r in rows), "A", sum(ok(r["A"]) for r in rows),
              "B", sum(ok(r["B"]) for r in rows), "oracle (any refined candidate right)",
              sum(any(right(c) for c in r["cands"]) for r in rows))
        for tau in (0.02, 0.05, 0.1, 0.2):
            for both in (False, True):
                n = fixed = broken = 0
                for r in rows:
                    def bad(c):
                        v = c["fsv"] if not math.isnan(c["fsv"]) else 1.0
                        w = c["fsv_rev"] if not math.isnan(c["fsv_rev"]) else 1.0
                        return v > tau or (both and w > tau) or c["tilt"] > 30
                    good = [c for c in r["cands"] if not bad(c)]
                    q = right(max(good, key=lambda c: c["exact"])) if good else ok(r["pipe"])
                    p = ok(r["pipe"])
                    n += q
                    fixed += q and not p
                    broken += p and not q
                print(f"  violation <= {tau:<4} {'both ways' if both else 'one way  '}: {n}/{len(rows)} "
                      f"fixed {fixed} broken {broken}")


if __name__ == "__main__":
    if len(sys.argv) >= 6 and sys.argv[1] == "run":
        run(sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5])
    elif len(sys.argv) >= 3 and sys.argv[1] == "rules":
        rules(sys.argv[2:])
    else:
        sys.exit(__doc__)
