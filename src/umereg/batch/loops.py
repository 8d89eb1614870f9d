"""Loop-closure verification: candidates from odometry, batch registration, accepted
closures as pose-graph edges (what ``umereg loops`` runs).

1. Scans: ``SEQ_DIR/velodyne/*`` (KITTI layout) or the point files in ``SEQ_DIR``, sorted
   by name; frame k is the k-th file.
2. Candidates: pairs ``(i, j)``, ``j - i >= min_gap``, whose odometry positions lie within
   ``radius`` (``umereg.loopclosure.propose_candidates``); without odometry, every pair
   with ``min_gap <= j - i <= all_pairs_within`` (0: no upper bound), for map merging.
3. Each candidate registers scan j (source) into scan i (target) with ``run_batch`` -
   every scan prepared once per worker however many candidates it is in; the odometry's
   ``inv(T_i) T_j`` rides along as the pair's initial guess, so each row says how far the
   answer is from it.
4. Accepted: registered, ``p_correct >= min_p`` (default: verdict ``ok``) and, with
   odometry, a relative rotation within ``max_odometry_deg`` (default 20 deg) of the
   odometry's. Odometry drifts by metres but by only a few degrees per 100 m, while the
   typical wrong answer on a revisit - a road driven the other way, which looks the
   same turned by 180 deg - is off by tens of degrees; such answers can come with a high
   ``p_correct`` (the clouds do lie well on each other), so the check stays on by
   default. ``max_odometry_m`` adds a translation check (off by default: drift).
5. Outputs in ``OUT``: ``candidates.csv`` (the batch list), ``batch/`` (rows, summary),
   ``loops.csv`` (accepted edges), ``loops.g2o`` (odometry vertices and edges plus the
   accepted closures; information from p_correct), ``loops.json`` (settings, counts) and,
   with ``optimize``, ``trajectory_optimized.kitti.txt`` / ``.tum.txt`` (gtsam,
   ``umereg[graph]``). With ground-truth poses, ``evaluation.json``: precision / recall of
   the accepted closures (``umereg.loopclosure.evaluate_loops``) and the trajectory error
   of the odometry and of the optimised trajectory.

Poses files: KITTI (12 numbers a line, 3x4 row-major) or TUM (``t x y z qx qy qz qw``);
``T_world_sensor`` of each scan, or KITTI camera-0 poses when a ``calib.txt`` is given
(``T_velo = inv(Tr) P Tr``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from umereg.batch.pairs import BatchPair
from umereg.datasets.base import PointsFile
from umereg.errors import InputError
from umereg.geometry import invert_T

SCAN_SUFFIXES = (".bin", ".ply", ".pcd", ".npy", ".las", ".laz", ".xyz", ".txt")


def list_scans(seq_dir: str | Path) -> list[Path]:
    """The scans of a sequence folder, in frame order."""
    seq = Path(seq_dir).expanduser()
    if not seq.is_dir():
        raise InputError(f"sequence folder {seq} does not exist")
    folder = seq / "velodyne" if (seq / "velodyne").is_dir() else seq
    scans = sorted(p for p in folder.iterdir() if p.is_file() and p.name.lower().endswith(SCAN_SUFFIXES)
                   and p.name not in ("calib.txt", "times.txt", "odometry.txt"))
    if len(scans) < 2:
        raise InputError(f"{folder} holds {len(scans)} scan files; loop closure needs at least 2")
    return scans


def read_poses(path: str | Path, calib: str | Path | None = None) -> np.ndarray:
    """(F, 4, 4) ``T_world_sensor`` from a KITTI or TUM poses file (see the module docstring)."""
    from umereg.datasets.kitti import read_kitti_calib, read_kitti_poses, velodyne_poses

    path = Path(path).expanduser()
    if not path.is_file():
        raise InputError(f"poses file {path} does not exist")
    first = next((ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")), [])
    if len(first) == 8:
        from umereg.posegraph import read_tum_poses

        poses = read_tum_poses(path)[1]
    else:
        poses = read_kitti_poses(path)
    if calib is not None:
        poses = velodyne_poses(poses, read_kitti_calib(calib))
    if not np.all(np.isfinite(poses)):
        raise InputError(f"{path}: poses hold NaN or Inf")
    return poses


def candidate_pairs(scans: list[Path], poses: np.ndarray | None, *, radius_m: float, min_gap: int,
                    max_per_frame: int | None, stride: int, all_pairs_within: int | None,
                    gt_poses: np.ndarray | None = None) -> tuple[list[tuple[int, int]], list[BatchPair]]:
    """The candidate ``(i, j)`` pairs and their batch pairs (source j into target i)."""
    from umereg.loopclosure import all_pairs_within as band
    from umereg.loopclosure import propose_candidates

    n = len(scans)
    for name, P in (("poses", poses), ("ground-truth poses", gt_poses)):
        if P is not None and len(P) != n:
            raise InputError(f"{n} scans but {len(P)} {name}: they must match one to one")
    if all_pairs_within is not None:
        cands = band(n, min_gap, all_pairs_within or None)
    elif poses is None:
        raise InputError("give odometry poses (--poses) or --all-pairs-within for candidates without them")
    else:
        cands = propose_candidates(poses, radius_m, min_gap, max_per_frame, stride)
    pairs = []
    for k, (i, j) in enumerate(cands):
        T_init = None if poses is None else invert_T(poses[i]) @ poses[j]
        T_gt = None if gt_poses is None else invert_T(gt_poses[i]) @ gt_poses[j]
        pairs.append(BatchPair(k, f"{i}-{j}", PointsFile.of(scans[j]), PointsFile.of(scans[i]), T_init, T_gt,
                               {"i": i, "j": j}))
    return cands, pairs


def _write_candidates(path: Path, pairs: list[BatchPair]) -> None:
    import csv

    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "source", "target", "T_init", "T_gt"])
        for p in pairs:
            cell = lambda T: "" if T is None else " ".join(repr(float(v)) for v in np.asarray(T).reshape(-1))  # noqa: E731
            w.writerow([p.id, p.source.path, p.target.path, cell(p.T_init), cell(p.T_gt)])


def accepted_rows(rows: list[dict[str, Any]], min_p: float | None, max_odometry_deg: float | None = None,
                  max_odometry_m: float | None = None) -> tuple[list[dict[str, Any]], int]:
    """Rows registered with enough evidence - ``p_correct >= min_p``, or verdict ``ok`` -
    and, where the row has an odometry guess, within ``max_odometry_deg`` /
    ``max_odometry_m`` of it. Returns ``(accepted, rejected by the odometry check)``."""
    out, vetoed = [], 0
    for r in rows:
        if not r.get("ok"):
            continue
        p = r.get("p_correct")
        if not ((min_p is None and r.get("verdict") == "ok") or (min_p is not None and p is not None and p >= min_p)):
            continue
        if "init_rre_deg" in r and (
                (max_odometry_deg is not None and r["init_rre_deg"] > max_odometry_deg)
                or (max_odometry_m is not None and r["init_rte_m"] > max_odometry_m)):
            vetoed += 1
            continue
        out.append(r)
    return out, vetoed


def _ate(P: np.ndarray, G: np.ndarray) -> dict[str, float]:
    d = np.linalg.norm(P[:, :3, 3] - G[:, :3, 3], axis=1)
    return {"rmse_m": float(np.sqrt(np.mean(d * d))), "max_m": float(d.max()), "end_m": float(d[-1])}


def verify_loops(seq_dir: str | Path, out_dir: str | Path, *, poses_path: str | Path | None = None,
                 calib: str | Path | None = None, radius_m: float = 10.0, min_gap: int = 50,
                 max_per_frame: int | None = 3, stride: int = 1, all_pairs_within: int | None = None,
                 min_p: float | None = None, max_odometry_deg: float | None = 20.0,
                 max_odometry_m: float | None = None, gt_poses_path: str | Path | None = None,
                 gt_calib: str | Path | None = None, optimize: bool = False, config: Any = None,
                 batch_options: dict[str, Any] | None = None, progress: bool = True) -> dict[str, Any]:
    """Run the loop-closure verification of the module docstring; returns ``loops.json``."""
    from umereg.batch.runner import run_batch
    from umereg.posegraph import (Edge, information_from_quality, odometry_edges, optimize_pose_graph,
                                  write_edges_csv, write_g2o, write_kitti_poses, write_tum_poses)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scans = list_scans(seq_dir)
    poses = read_poses(poses_path, calib) if poses_path is not None else None
    gt = read_poses(gt_poses_path, gt_calib) if gt_poses_path is not None else None
    cands, pairs = candidate_pairs(scans, poses, radius_m=radius_m, min_gap=min_gap, max_per_frame=max_per_frame,
                                   stride=stride, all_pairs_within=all_pairs_within, gt_poses=gt)
    if not pairs:
        raise InputError(f"no loop-closure candidates among {len(scans)} scans (radius {radius_m} m, min gap "
                         f"{min_gap} frames): widen --radius or lower --min-gap")
    _write_candidates(out / "candidates.csv", pairs)
    summary = run_batch(pairs, out / "batch", config, progress=progress,
                        list_info={"list": str(out / "candidates.csv"), "loops": True}, **(batch_options or {}))
    from umereg.batch.runner import read_rows

    rows = read_rows(out / "batch" / "rows.jsonl")
    acc, vetoed = accepted_rows(rows, min_p, max_odometry_deg, max_odometry_m)
    loop_edges = []
    for r in acc:
        i, j = int(r["metadata"]["i"]), int(r["metadata"]["j"])
        loop_edges.append(Edge(i, j, np.asarray(r["T_target_source"]), information_from_quality(None, r["p_correct"]),
                               kind="loop", metadata={"p_correct": r["p_correct"], "verdict": r["verdict"],
                                                      "fitness": r.get("fitness")}))
    write_edges_csv(out / "loops.csv", loop_edges)
    odo_edges = odometry_edges(poses) if poses is not None else []
    write_g2o(out / "loops.g2o", poses, odo_edges + loop_edges)
    result: dict[str, Any] = {
        "n_scans": len(scans), "n_candidates": len(cands), "n_accepted": len(loop_edges),
        "acceptance": (f"p_correct >= {min_p}" if min_p is not None else "verdict ok")
                      + (f", within {max_odometry_deg} deg of the odometry" if poses is not None and max_odometry_deg
                         is not None else "")
                      + (f", within {max_odometry_m} m of the odometry" if poses is not None and max_odometry_m
                         is not None else ""),
        "rejected_by_odometry_check": vetoed,
        "candidates": {"radius_m": radius_m, "min_gap_frames": min_gap, "max_per_frame": max_per_frame,
                       "stride": stride, "all_pairs_within": all_pairs_within,
                       "source": "odometry" if all_pairs_within is None else "frame band"},
        "batch": {k: summary[k] for k in ("n_errors", "verdicts", "throughput")},
        "files": {"candidates": "candidates.csv", "rows": "batch/rows.jsonl", "loops_csv": "loops.csv",
                  "g2o": "loops.g2o"},
    }
    optimised = None
    if optimize:
        if poses is None:
            raise InputError("--optimize needs odometry poses (--poses): they are the graph's initial guess")
        optimised = optimize_pose_graph(poses, odo_edges + loop_edges, fixed=(0,))
        write_kitti_poses(out / "trajectory_optimized.kitti.txt", optimised)
        write_tum_poses(out / "trajectory_optimized.tum.txt", optimised)
        result["files"].update(kitti="trajectory_optimized.kitti.txt", tum="trajectory_optimized.tum.txt")
    if gt is not None:
        from umereg.loopclosure import evaluate_loops

        triples = [(int(r["metadata"]["i"]), int(r["metadata"]["j"]), np.asarray(r["T_target_source"])) for r in acc]
        ev = evaluate_loops(triples, cands, gt, radius_m, min_gap)
        ev["trajectory"] = {}
        if poses is not None:
            ev["trajectory"]["odometry"] = _ate(poses, gt)
        if optimised is not None:
            ev["trajectory"]["optimized"] = _ate(optimised, gt)
        (out / "evaluation.json").write_text(json.dumps(_clean(ev), indent=2) + "\n")
        result["evaluation"] = {k: ev[k] for k in ("precision", "recall", "recall_all", "tp", "fp", "n_accepted",
                                                    "n_true_in_candidates", "n_true_loops")}
        result["evaluation"]["trajectory"] = ev["trajectory"]
        result["files"]["evaluation"] = "evaluation.json"
    (out / "loops.json").write_text(json.dumps(_clean(result), indent=2) + "\n")
    return result


def _clean(obj: Any) -> Any:
    from umereg.benchmarks.summary import json_clean

    return json_clean(obj)
