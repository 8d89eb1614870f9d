"""Accuracy and per-stage timings on the 21 real KITTI pairs of ../shared/data/kitti.

    .venv/bin/python scripts/eval_kitti_pairs.py --out runs/kitti21 [--yaw-trials 1] [--coloring geometric]
        [--variant none|fov180|tilt15] [--variant-seed 0]

Each pair is registered as given and, per yaw trial, with a random yaw in [30, 180] deg
applied to the source (GT adjusted). Writes results.jsonl, summary.json and config.json;
the summary also splits the pairs that use frame 15 (kept out of training) from the rest,
and gives RR per distance bin ([0,10), [10,20), [20,30), [30,50) m) in every group.
The issue's protocol is ``--yaw-trials 5`` (126 problems).

Hard variants (the "Hard pairs" issue), combined with the same yaw trials (the yaws are
drawn exactly as without a variant, so the runs line up problem by problem):

* ``--variant fov180``: before the yaw, the source keeps only a 180 deg horizontal field of
  view (in its own sensor frame) centred at a random azimuth;
* ``--variant tilt15``: before the yaw, the source is rotated by 15 deg about a random
  horizontal axis (a tilted mount); the GT absorbs it, T = T_gt @ inv(R_yaw @ R_tilt).

The variant's random draws come from their own generator (``--variant-seed``), one draw per
problem.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import umereg
from umereg.cli.app import parse_overrides
from umereg.config import preset
from umereg.datasets.kitti import read_pairs_table
from umereg.geometry import invert_T, make_T, rotation_z, transform_points
from umereg.io import read_points
from umereg.metrics import KITTI_5DEG_2M, NORMAL_PRECISION, STRICT_PRECISION, registration_errors, registration_recall


# frame 15 is never used in training (umereg.training.data): the pairs with it are reported
# separately as the real validation set of a learned coloring
VALIDATION_FRAME = 15
VARIANTS = ("none", "fov180", "tilt15")
DISTANCE_BINS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 50.0))
FOV_DEG = 180.0
TILT_DEG = 15.0


def rotation_about_axis(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """4x4 rotation by ``angle_deg`` about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    th = np.radians(angle_deg)
    return make_T(np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * K @ K, np.zeros(3))


def limit_fov(points: np.ndarray, fov_deg: float, centre_deg: float) -> np.ndarray:
    """The points within a horizontal field of view ``fov_deg`` centred on azimuth ``centre_deg``
    (same rule as ``umereg.sim.limit_fov``, without importing the simulator)."""
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0])) - float(centre_deg)
    az = (az + 180.0) % 360.0 - 180.0
    return points[np.abs(az) <= fov_deg / 2.0]


def apply_variant(points: np.ndarray, variant: str, vrng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """``(source points, S, info)``: the variant applied to the source (before the yaw); the
    GT of the modified source is ``T_gt @ inv(S)``."""
    if variant == "fov180":
        centre = float(vrng.uniform(-180.0, 180.0))
        return limit_fov(points, FOV_DEG, centre), np.eye(4), {"fov_deg": FOV_DEG, "fov_centre_deg": centre}
    if variant == "tilt15":
        az = float(vrng.uniform(0.0, 360.0))
        S = rotation_about_axis(np.array([np.cos(np.radians(az)), np.sin(np.radians(az)), 0.0]), TILT_DEG)
        return transform_points(S, points), S, {"tilt_deg": TILT_DEG, "tilt_axis_azimuth_deg": az}
    return points, np.eye(4), {}


def distance_bin(d: float) -> str | None:
    for lo, hi in DISTANCE_BINS:
        if lo <= d < hi:
            return f"[{lo:g},{hi:g})"
    return None


def load_pairs(root: Path):
    return read_pairs_table(root / "pairs.txt")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared/data/kitti")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--yaw-trials", type=int, default=1)
    ap.add_argument("--coloring", default="geometric")
    ap.add_argument("--weights", default=None)
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], help="extra overrides key=value (JSON values)")
    ap.add_argument("--variant", choices=VARIANTS, default="none",
                    help="fov180: source cut to a 180 deg FOV; tilt15: source tilted 15 deg about a random horizontal axis")
    ap.add_argument("--variant-seed", type=int, default=0, help="seed of the variant's random draws")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    overrides = {"coloring.kind": args.coloring, "coloring.weights": args.weights}
    overrides.update(parse_overrides(args.set))
    cfg = preset("outdoor").with_overrides(**overrides)
    cfg.save(args.out / "config.json")
    pipeline = umereg.Pipeline(cfg)
    rng = np.random.default_rng(2024)  # the yaws: the same with or without a variant
    vrng = np.random.default_rng([2024, VARIANTS.index(args.variant), args.variant_seed])
    pairs = load_pairs(args.root)
    if args.limit:
        pairs = pairs[: args.limit]
    scans = {}
    rows = []
    with open(args.out / "results.jsonl", "w") as fh:
        for seq, src, tgt, T_gt in pairs:
            for trial in range(1 + args.yaw_trials):
                yaw = 0.0 if trial == 0 else float(rng.uniform(30, 180) * rng.choice([-1, 1]))
                for f in (src, tgt):
                    if f not in scans:
                        scans[f] = read_points(args.root / f"sequences/{seq}/velodyne/{f}.bin")
                R_yaw = make_T(rotation_z(yaw), np.zeros(3))
                varied, S, vinfo = apply_variant(scans[src], args.variant, vrng)
                source = transform_points(R_yaw, varied)
                T = T_gt @ invert_T(R_yaw @ S)
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    res = pipeline.register(source, scans[tgt])
                wall = time.perf_counter() - t0
                rre, rte = registration_errors(res.T_target_source, T)
                rre_c, rte_c = registration_errors(res.T_target_source_coarse, T)
                row = dict(seq=seq, src=src, tgt=tgt, yaw=yaw, rre=float(rre), rte=float(rte), rre_coarse=float(rre_c),
                           rte_coarse=float(rte_c), confidence=res.confidence, score=res.score, fitness=res.fitness,
                           time_s=wall, timings=res.timings, info=res.info, variant=args.variant,
                           distance_m=float(np.linalg.norm(T[:3, 3])),
                           rotation_deg=float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))),
                           n_source_points=int(len(source)), **vinfo)
                rows.append(row)
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                print(f"{src}->{tgt} yaw {yaw:7.1f}: RRE {rre:7.3f} RTE {rte:7.3f} (coarse {rre_c:6.2f}/{rte_c:6.2f}) "
                      f"conf {res.confidence:.2f} {wall:.1f}s", flush=True)
    summary = {}
    frame15 = [r for r in rows if VALIDATION_FRAME in (int(r["src"]), int(r["tgt"]))]
    others = [r for r in rows if VALIDATION_FRAME not in (int(r["src"]), int(r["tgt"]))]
    groups = (("as_given", [r for r in rows if r["yaw"] == 0]), ("yawed", [r for r in rows if r["yaw"] != 0]),
              ("all", rows), ("frame15", frame15), ("frames0to5", others))
    for name, sel in groups:
        if not sel:
            continue
        rre = np.array([r["rre"] for r in sel])
        rte = np.array([r["rte"] for r in sel])
        rre_c = np.array([r["rre_coarse"] for r in sel])
        rte_c = np.array([r["rte_coarse"] for r in sel])
        summary[name] = dict(
            n_pairs=len(sel),
            rr_normal=registration_recall(rre, rte, *NORMAL_PRECISION),
            rr_strict=registration_recall(rre, rte, *STRICT_PRECISION),
            rr_5deg_2m=registration_recall(rre, rte, *KITTI_5DEG_2M),
            rr_normal_coarse=registration_recall(rre_c, rte_c, *NORMAL_PRECISION),
            rr_5deg_2m_coarse=registration_recall(rre_c, rte_c, *KITTI_5DEG_2M),
            mrre=float(rre.mean()), mrte=float(rte.mean()),
            median_time_s=float(np.median([r["time_s"] for r in sel])),
            median_stage_s={k: float(np.median([r["timings"][k] for r in sel])) for k in sel[0]["timings"]},
        )
        by_dist = {}
        for lo, hi in DISTANCE_BINS:
            label = f"[{lo:g},{hi:g})"
            b = [r for r in sel if distance_bin(r["distance_m"]) == label]
            if b:
                e_r, e_t = np.array([r["rre"] for r in b]), np.array([r["rte"] for r in b])
                by_dist[label] = dict(n_pairs=len(b), rr_normal=registration_recall(e_r, e_t, *NORMAL_PRECISION),
                                      rr_5deg_2m=registration_recall(e_r, e_t, *KITTI_5DEG_2M))
        summary[name]["by_distance"] = by_dist
    summary["variant"] = args.variant
    summary["variant_seed"] = args.variant_seed
    summary["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    summary["command"] = " ".join(sys.argv)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
