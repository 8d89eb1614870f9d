"""SEM ablation with the oracle coloring: does equalising the sampling make local UME
descriptors of the same place agree?

For each pair and each SEM method (``voxel`` = no SEM, plain snapped voxel grid;
``range_image``; ``poisson``), both scans go through the SEM, then:

1. oracle coloring f(p) = phi(T_world_cloud p) (method-independent, exactly invariant to
   the motion, so sampling is the only thing that differs between the two clouds);
2. keypoints: ``--keypoints`` random source SEM points whose GT-transformed position has a
   target SEM point within rho; the target keypoint is that nearest target SEM point;
3. local UME descriptors (R = 5 m, <= 750 neighbours) on both sides;
4. RTUME per GT-matched pair -> hypothesis -> (RRE, RTE) vs GT: the share within
   (1.5 deg, 0.6 m) and (5 deg, 2 m);
5. d_pF top-1: is the true partner the d_pF-nearest of all target keypoints?

Pairs: simulated HDL-64 pairs (``umereg.sim.simulate_pair``) and the real KITTI pairs in
``shared/data/kitti/pairs.txt``. Results go to ``--out`` (JSON) and a table on stdout.

    .venv/bin/python scripts/sem_ablation.py --out runs/sem_ablation.json
    .venv/bin/python scripts/sem_ablation.py --sets kitti --methods voxel,range_image --keypoints 500
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from umereg.coloring.oracle import OracleColoring
from umereg.config import SEMConfig
from umereg.estimation import rtume
from umereg.geometry import KDTree, transform_points
from umereg.metrics import registration_errors
from umereg.sem import equalize
from umereg.ume.descriptors import local_ume
from umereg.ume.distance import dpf_nearest, grassmann_bases, projection_vectors

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
RHO = 0.3


def kitti_pairs(limit: int | None):
    root = DATA / "kitti"
    rows = []
    for line in (root / "pairs.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        a = line.split()
        T = np.eye(4)
        T[:3, :] = np.array(a[5:17], dtype=np.float64).reshape(3, 4)
        rows.append((a[0], a[1], a[2], T))
    cache = {}

    def load(seq, frame):
        key = (seq, frame)
        if key not in cache:
            p = root / "sequences" / seq / "velodyne" / f"{frame}.bin"
            cache[key] = np.fromfile(p, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        return cache[key]

    for seq, src, tgt, T in rows[:limit]:
        yield f"kitti {seq}/{src}->{tgt}", (seq, src), (seq, tgt), load(seq, src), load(seq, tgt), T


def sim_pairs(n: int):
    from umereg.sim import simulate_pair

    specs = [(w, d) for w in range(0, 10) for d in (5.0, 10.0)][:n]
    for w, d in specs:
        s, t, T = simulate_pair(world_seed=w, sensor="hdl64", distance_m=d, yaw_deg=0.0, seed=0)
        yield (f"sim w{w} d{d:.0f}", ("sim", w, d, "s"), ("sim", w, d, "t"),
               s[:, :3].astype(np.float64), t[:, :3].astype(np.float64), T)


def self_pairs(yaw_deg: float = 7.0):
    """Each real KITTI scan against itself turned by ``yaw_deg`` about the sensor axis: the
    sampling is identical, so what is left is the voxel quantisation in two frames."""
    from umereg.geometry import make_T, rotation_z

    T = make_T(rotation_z(yaw_deg), np.zeros(3))
    for p in sorted((DATA / "kitti" / "sequences" / "00" / "velodyne").glob("*.bin"))[:3]:
        pts = np.fromfile(p, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        yield (f"self {p.stem} yaw {yaw_deg:g}", ("self", p.stem, "s"), ("self", p.stem, "t"), pts,
               transform_points(T, pts), T)


def evaluate(src_sem, tgt_sem, T, *, n_kp: int, seed: int, radius: float, max_nn: int, exact_centres: bool = False):
    """GT-matched keypoints -> descriptors -> RTUME errors and d_pF top-1."""
    rng = np.random.default_rng(seed)
    src_in_t = transform_points(T, src_sem)
    d, j = KDTree(tgt_sem).nearest(src_in_t)
    cand = np.flatnonzero(d <= RHO)
    if len(cand) < 10:
        return None
    pick = rng.choice(cand, size=min(n_kp, len(cand)), replace=False)
    kp_s, kp_t = src_sem[pick], tgt_sem[j[pick]]
    if exact_centres:  # the target ball centred on the GT image of the source keypoint
        kp_t = src_in_t[pick]
    col = OracleColoring(np.eye(4), seed=seed)
    f_s = col.with_pose(T)(src_sem)  # world = target frame
    f_t = col.with_pose(np.eye(4))(tgt_sem)
    G, vs = local_ume(src_sem, f_s, kp_s, radius=radius, max_nn=max_nn, seed=seed)
    H, vt = local_ume(tgt_sem, f_t, kp_t, radius=radius, max_nn=max_nn, seed=seed + 1)
    ok = vs & vt
    G, H, kp_s, kp_t = G[ok], H[ok], kp_s[ok], kp_t[ok]
    if len(G) < 10:
        return None
    R, t = rtume(G, H, kp_s, kp_t)
    Te = np.zeros((len(R), 4, 4))
    Te[:, :3, :3], Te[:, :3, 3], Te[:, 3, 3] = R, t, 1.0
    rre, rte = registration_errors(Te, np.broadcast_to(T, Te.shape))
    v_s = projection_vectors(grassmann_bases(G))
    v_t = projection_vectors(grassmann_bases(H))
    arg, _, _, _ = dpf_nearest(v_s, v_t)
    return {
        "n": int(len(G)),
        "within_1.5deg_0.6m": float(np.mean((rre <= 1.5) & (rte <= 0.6))),
        "within_5deg_2m": float(np.mean((rre <= 5.0) & (rte <= 2.0))),
        "median_rre_deg": float(np.median(rre)),
        "median_rte_m": float(np.median(rte)),
        "dpf_top1": float(np.mean(arg == np.arange(len(G)))),
    }


KEYS = ("within_1.5deg_0.6m", "within_5deg_2m", "dpf_top1", "median_rre_deg", "median_rte_m")


def _distance(row) -> float:
    if "distance_m" in row:
        return row["distance_m"]
    if row["set"] == "kitti":  # older result files: look the pair up
        seq, rest = row["pair"].split()[1].split("/")
        src, tgt = rest.split("->")
        for line in (DATA / "kitti" / "pairs.txt").read_text().splitlines():
            a = line.split()
            if not line.startswith("#") and a[:3] == [seq, src, tgt]:
                return float(a[3])
    return float("nan")


def summarise(results: list, methods: list) -> dict:
    """Means over pairs per set, and for KITTI also per distance group (< 8 m, >= 8 m)."""
    groups: dict = {}
    for r in results:
        groups.setdefault(r["set"], []).append(r)
        if r["set"] == "kitti":
            groups.setdefault("kitti <8m" if _distance(r) < 8.0 else "kitti >=8m", []).append(r)
    summary = {}
    for name, rows in groups.items():
        summary[name] = {}
        for m in methods:
            vals = [r["methods"][m] for r in rows if r["methods"].get(m)]
            if not vals:
                continue
            summary[name][m] = {k: float(np.mean([v[k] for v in vals])) for k in KEYS}
            summary[name][m]["pairs"] = len(vals)
            summary[name][m]["keypoints_per_pair"] = float(np.mean([v["n"] for v in vals]))
    return summary


def print_summary(summary: dict) -> None:
    print("\nmean over pairs: share of GT-matched RTUME hypotheses within (1.5 deg, 0.6 m) / (5 deg, 2 m), d_pF top-1")
    for set_name, per in summary.items():
        base = per.get("voxel", {}).get("within_1.5deg_0.6m")
        for m, s in per.items():
            ratio = f"  x{s['within_1.5deg_0.6m'] / base:.2f} vs voxel" if base else ""
            print(f"  {set_name:11s} {m:12s} {s['within_1.5deg_0.6m']:.3f}  {s['within_5deg_2m']:.3f}  "
                  f"top1 {s['dpf_top1']:.3f}  median RRE {s['median_rre_deg']:.2f} deg RTE {s['median_rte_m']:.2f} m  "
                  f"({s['pairs']} pairs, ~{s['keypoints_per_pair']:.0f} kp){ratio}")


def main() -> None:
    global RHO
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="sim,kitti", help="comma list: sim, kitti, self (a scan vs itself turned)")
    ap.add_argument("--methods", default="voxel,range_image,poisson")
    ap.add_argument("--sim-pairs", type=int, default=6)
    ap.add_argument("--kitti-limit", type=int, default=None)
    ap.add_argument("--keypoints", type=int, default=1000)
    ap.add_argument("--radius", type=float, default=5.0)
    ap.add_argument("--max-nn", type=int, default=750)
    ap.add_argument("--poisson-trim-rho", type=float, default=10.0,
                    help="Poisson trim in rho (10 = the reference's 3 m rule for NKSR)")
    ap.add_argument("--exact-centres", action="store_true",
                    help="centre the target neighbourhood on the GT-transformed source keypoint itself "
                         "(removes the up-to-rho keypoint offset, leaving sampling as the only difference)")
    ap.add_argument("--rho", type=float, default=RHO, help="SEM voxel size (m)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--summarise", type=Path, default=None, help="only print the summary of a result file")
    args = ap.parse_args()
    if args.summarise is not None:
        res = json.loads(args.summarise.read_text())["pairs"]
        print_summary(summarise(res, sorted({m for r in res for m in r["methods"]}, key=args.methods.split(",").index)))
        return
    RHO = args.rho
    methods = args.methods.split(",")
    # lengths kept in metres when rho changes: Poisson trim 3 m, longest mesh edge 6 m
    cfgs = {m: SEMConfig(method=m, voxel_size=RHO, trim_rho=args.poisson_trim_rho * 0.3 / RHO,
                         max_edge_rho=20.0 * 0.3 / RHO) for m in methods}
    sem_cache: dict = {}
    sem_time: dict = {m: [] for m in methods}
    results = []
    sets = args.sets.split(",")
    gens = []
    if "sim" in sets:
        gens.append(("sim", sim_pairs(args.sim_pairs)))
    if "kitti" in sets:
        gens.append(("kitti", kitti_pairs(args.kitti_limit)))
    if "self" in sets:
        gens.append(("self", self_pairs()))
    for set_name, gen in gens:
        for name, ks, kt, src, tgt, T in gen:
            row = {"set": set_name, "pair": name, "distance_m": float(np.linalg.norm(T[:3, 3])), "methods": {}}
            for m in methods:
                for key, pts in ((ks, src), (kt, tgt)):
                    if (m, key) not in sem_cache:
                        t0 = time.perf_counter()
                        sem_cache[(m, key)] = equalize(pts, cfgs[m], seed=args.seed)
                        sem_time[m].append(time.perf_counter() - t0)
                r = evaluate(sem_cache[(m, ks)], sem_cache[(m, kt)], T, n_kp=args.keypoints,
                             seed=args.seed, radius=args.radius, max_nn=args.max_nn,
                             exact_centres=args.exact_centres)
                row["methods"][m] = r
            results.append(row)
            print(name, {m: (None if r is None else (round(r["within_1.5deg_0.6m"], 3), round(r["within_5deg_2m"], 3),
                                                   round(r["dpf_top1"], 3)))
                         for m, r in row["methods"].items()}, flush=True)
            if set_name in ("sim", "self"):  # these scans are not shared between pairs
                for m in methods:
                    sem_cache.pop((m, ks), None)
                    sem_cache.pop((m, kt), None)
    summary = summarise(results, methods)
    print_summary(summary)
    print("SEM seconds per scan (median):", {m: round(float(np.median(v)), 3) for m, v in sem_time.items() if v})
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "summary": summary,
                                        "pairs": results}, indent=2))


if __name__ == "__main__":
    main()
