"""Accuracy and per-stage timings on the real KITTI pairs of a ``pairs.txt`` table
(``../shared/data/kitti``: 21 pairs of sequence 00), as given, yawed, and in two hard variants.

    umereg bench-kitti-pairs --root ../shared/data/kitti --out runs/kitti21 --yaw-trials 5 \\
        [--coloring learned] [--variant none|fov180|tilt15] [--variant-seed 0] [--set KEY=VALUE ...]

Each pair is registered as given and, per yaw trial, with a random yaw in [30, 180] deg
(either sign) applied to the source, the ground truth adjusted; ``--yaw-trials 5`` is the
project's protocol (126 problems). The yaws come from one generator (seed 2024) whatever
the variant, so runs line up problem by problem. Variants, applied to the source before the
yaw, each problem drawing from its own generator (``--variant-seed``):

* ``fov180``: only a 180 deg horizontal field of view, centred at a random azimuth, is kept
  (``umereg.sim.limit_fov``);
* ``tilt15``: the source is rotated by 15 deg about a random horizontal axis (a tilted
  mount); the ground truth absorbs it, ``T = T_gt @ inv(R_yaw @ S)``.

Writes ``results.jsonl`` (one row per problem), ``summary.json`` (RR normal / strict /
(5 deg, 2 m), before and after ICP, mean errors, median times, RR by distance bin; for the
problems as given, yawed, all, those with frame 15 - never used in training - and the
rest) and the resolved ``config.json``.
"""

from __future__ import annotations

import json
import resource
import time
import warnings
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from umereg.errors import InputError

VALIDATION_FRAME = 15  # never used in training (umereg.training.data): the real validation pairs
VARIANTS = ("none", "fov180", "tilt15")
DISTANCE_BINS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 50.0))
FOV_DEG = 180.0
TILT_DEG = 15.0
YAW_SEED = 2024


def apply_variant(points: np.ndarray, variant: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """``(source points, S, info)``: ``variant`` applied to a sensor-frame source scan; the
    ground truth of the changed source is ``T_gt @ inv(S)``."""
    from umereg.geometry import axis_angle_to_R, make_T, transform_points

    if variant == "fov180":
        from umereg.sim import limit_fov

        centre = float(rng.uniform(-180.0, 180.0))
        return limit_fov(points, FOV_DEG, centre), np.eye(4), {"fov_deg": FOV_DEG, "fov_centre_deg": centre}
    if variant == "tilt15":
        az = float(rng.uniform(0.0, 360.0))
        axis = np.array([np.cos(np.radians(az)), np.sin(np.radians(az)), 0.0])
        S = make_T(axis_angle_to_R(axis, np.radians(TILT_DEG)), np.zeros(3))
        return transform_points(S, points), S, {"tilt_deg": TILT_DEG, "tilt_axis_azimuth_deg": az}
    if variant != "none":
        raise InputError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    return points, np.eye(4), {}


def distance_bin(d: float) -> str | None:
    """The label of the distance bin holding ``d`` metres (None: beyond the last)."""
    for lo, hi in DISTANCE_BINS:
        if lo <= d < hi:
            return f"[{lo:g},{hi:g})"
    return None


def problems(root: Path, yaw_trials: int, limit: int = 0) -> list[tuple[str, str, str, float, np.ndarray]]:
    """``(seq, source frame, target frame, yaw_deg, T_gt)`` per problem, in run order: each
    pair of ``root/pairs.txt`` (the first ``limit`` when > 0) as given, then its yaw trials."""
    from umereg.datasets.kitti import read_pairs_table

    if yaw_trials < 0:
        raise InputError(f"yaw trials must be >= 0, got {yaw_trials}")
    table = Path(root) / "pairs.txt"
    if not table.is_file():
        raise InputError(f"{table} does not exist: --root must be a KITTI folder holding pairs.txt and sequences/")
    pairs = read_pairs_table(table)
    if limit:
        pairs = pairs[:limit]
    rng = np.random.default_rng(YAW_SEED)
    out = []
    for seq, src, tgt, T_gt in pairs:
        for trial in range(1 + yaw_trials):
            yaw = 0.0 if trial == 0 else float(rng.uniform(30, 180) * rng.choice([-1, 1]))
            out.append((seq, src, tgt, yaw, T_gt))
    return out


def summarise(rows: list[dict]) -> dict:
    """RR, mean errors, median times and RR per distance bin of result rows, per group."""
    from umereg.metrics import KITTI_5DEG_2M, NORMAL_PRECISION, STRICT_PRECISION, registration_recall

    frame15 = [r for r in rows if VALIDATION_FRAME in (int(r["src"]), int(r["tgt"]))]
    groups = (("as_given", [r for r in rows if r["yaw"] == 0]), ("yawed", [r for r in rows if r["yaw"] != 0]),
              ("all", rows), ("frame15", frame15), ("frames0to5", [r for r in rows if r not in frame15]))
    summary: dict = {}
    for name, sel in groups:
        if not sel:
            continue
        err = {k: np.array([r[k] for r in sel]) for k in ("rre", "rte", "rre_coarse", "rte_coarse")}
        summary[name] = dict(
            n_pairs=len(sel),
            rr_normal=registration_recall(err["rre"], err["rte"], *NORMAL_PRECISION),
            rr_strict=registration_recall(err["rre"], err["rte"], *STRICT_PRECISION),
            rr_5deg_2m=registration_recall(err["rre"], err["rte"], *KITTI_5DEG_2M),
            rr_normal_coarse=registration_recall(err["rre_coarse"], err["rte_coarse"], *NORMAL_PRECISION),
            rr_5deg_2m_coarse=registration_recall(err["rre_coarse"], err["rte_coarse"], *KITTI_5DEG_2M),
            mrre=float(err["rre"].mean()), mrte=float(err["rte"].mean()),
            median_time_s=float(np.median([r["time_s"] for r in sel])),
            median_stage_s={k: float(np.median([r["timings"].get(k, 0.0) for r in sel])) for k in sel[0]["timings"]},
        )
        by_distance = {}
        for lo, hi in DISTANCE_BINS:
            label = f"[{lo:g},{hi:g})"
            b = [r for r in sel if distance_bin(r["distance_m"]) == label]
            if b:
                e_r, e_t = np.array([r["rre"] for r in b]), np.array([r["rte"] for r in b])
                by_distance[label] = dict(n_pairs=len(b), rr_normal=registration_recall(e_r, e_t, *NORMAL_PRECISION),
                                          rr_5deg_2m=registration_recall(e_r, e_t, *KITTI_5DEG_2M))
        summary[name]["by_distance"] = by_distance
    return summary


def run(root: Path, out: Path, config, yaw_trials: int = 1, variant: str = "none", variant_seed: int = 0,
        limit: int = 0, command: str = "", progress: Callable[[Iterable], Iterable] | None = None,
        log: Callable[[str], None] | None = None) -> dict:
    """Register every problem of :func:`problems` with ``config`` (a ``RegistrationConfig``);
    write ``results.jsonl``, ``summary.json`` and ``config.json`` under ``out``; return the summary."""
    import umereg
    from umereg.benchmarks.summary import json_clean
    from umereg.geometry import invert_T, make_T, rotation_angle_deg, rotation_z, transform_points
    from umereg.io import read_points
    from umereg.metrics import registration_errors

    if variant not in VARIANTS:
        raise InputError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    root, out = Path(root), Path(out)
    todo = problems(root, yaw_trials, limit)
    if not todo:
        raise InputError(f"{root / 'pairs.txt'} lists no pairs")
    for seq, src, tgt, _, _ in todo:
        for f in (src, tgt):
            path = root / f"sequences/{seq}/velodyne/{f}.bin"
            if not path.is_file():
                raise InputError(f"{path} does not exist (listed in {root / 'pairs.txt'})")
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / "config.json")
    pipeline = umereg.Pipeline(config)
    variant_rng = np.random.default_rng([YAW_SEED, VARIANTS.index(variant), variant_seed])
    scans: dict[str, np.ndarray] = {}
    rows = []
    log = log or (lambda msg: None)
    with open(out / "results.jsonl", "w") as fh:
        for seq, src, tgt, yaw, T_gt in (progress or (lambda x: x))(todo):
            for f in (src, tgt):
                if f not in scans:
                    scans[f] = read_points(root / f"sequences/{seq}/velodyne/{f}.bin")
            R_yaw = make_T(rotation_z(yaw), np.zeros(3))
            varied, S, vinfo = apply_variant(scans[src], variant, variant_rng)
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
                       p_correct=res.p_correct, verdict=res.verdict, time_s=wall, timings=res.timings, info=res.info,
                       variant=variant, distance_m=float(np.linalg.norm(T[:3, 3])),
                       rotation_deg=float(rotation_angle_deg(T[:3, :3])),
                       n_source_points=int(len(source)), **vinfo)
            rows.append(row)
            fh.write(json.dumps(json_clean(row)) + "\n")
            fh.flush()
            log(f"{src}->{tgt} yaw {yaw:7.1f}: RRE {rre:7.3f} RTE {rte:7.3f} (coarse {rre_c:6.2f}/{rte_c:6.2f}) "
                f"conf {res.confidence:.2f} {wall:.1f}s")
    summary = summarise(rows)
    summary["variant"] = variant
    summary["variant_seed"] = variant_seed
    summary["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    summary["command"] = command
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary

