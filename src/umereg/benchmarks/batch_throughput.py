"""Throughput of ``umereg batch``: engines x cloud reuse on a list where every scan is in
several pairs.

    python -m umereg.benchmarks.batch_throughput SEQ_DIR --out DIR [--scans 20] [--span 5]
        [--workers 2] [--engines local,ray] [--pause-pids PID,...]

The list: scans ``0 .. scans-1`` of ``SEQ_DIR`` (KITTI layout, e.g. from ``umereg
simulate``), every pair ``(i, i + k)`` for ``k = 1 .. span`` - each scan in ``span`` to
``2 span`` pairs, the shape of a loop-closure or map-merging batch. Each configuration
runs into its own folder (``DIR/<engine>_<reuse|noreuse>``); ``DIR/throughput.json`` and
``DIR/throughput.md`` hold pairs per minute, wall and worker CPU seconds and clouds
prepared per pair. ``--pause-pids`` stops other processes (SIGSTOP) for the timings and
resumes them after. Ground truth from the sequence's poses gives each run's recall too.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np


def sequence_pairs(seq_dir: Path, n_scans: int, span: int):
    """The batch pairs of the module docstring, with ground truth from the sequence's poses."""
    from umereg.batch.loops import list_scans, read_poses
    from umereg.batch.pairs import BatchPair
    from umereg.datasets.base import PointsFile
    from umereg.geometry import invert_T

    scans = list_scans(seq_dir)[:n_scans]
    root = seq_dir.parent.parent
    poses_file = root / "poses" / f"{seq_dir.name}.txt"
    gt = read_poses(poses_file, seq_dir / "calib.txt")[:n_scans] if poses_file.is_file() else None
    pairs = []
    for i in range(len(scans)):
        for j in range(i + 1, min(len(scans), i + span + 1)):
            T = None if gt is None else invert_T(gt[i]) @ gt[j]
            pairs.append(BatchPair(len(pairs), f"{i}-{j}", PointsFile.of(scans[j]), PointsFile.of(scans[i]), None, T,
                                   {"i": i, "j": j}))
    return pairs


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from umereg.batch.runner import run_batch
    from umereg.benchmarks.speed import parse_pids, paused
    from umereg.config import preset

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("seq_dir", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scans", type=int, default=20)
    ap.add_argument("--span", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--engines", default="local,ray")
    ap.add_argument("--pause-pids", default="")
    a = ap.parse_args(argv)
    pairs = sequence_pairs(a.seq_dir, a.scans, a.span)
    uses = np.bincount([p.metadata[k] for p in pairs for k in ("i", "j")])
    cfg = preset("outdoor")
    report: dict[str, Any] = {"list": {"seq_dir": str(a.seq_dir), "scans": a.scans, "span": a.span,
                                       "pairs": len(pairs), "pairs_per_scan_min": int(uses.min()),
                                       "pairs_per_scan_max": int(uses.max())},
                              "workers": a.workers, "runs": []}
    with paused(parse_pids(a.pause_pids)) as stopped:
        report["paused_pids"] = stopped
        for engine in [e.strip() for e in a.engines.split(",") if e.strip()]:
            for reuse in (True, False):
                out = a.out / f"{engine}_{'reuse' if reuse else 'noreuse'}"
                shutil.rmtree(out, ignore_errors=True)
                t0 = time.perf_counter()
                s = run_batch(pairs, out, cfg, engine=engine, workers=a.workers, reuse=reuse, progress=False)
                wall = time.perf_counter() - t0  # including worker / Ray start-up
                th = s["throughput"]
                report["runs"].append({
                    "engine": engine, "reuse": reuse, "wall_s": wall, "pairs_per_min": 60 * len(pairs) / wall,
                    "cpu_s_in_workers": th["cpu_s_in_workers"], "clouds_prepared": th["clouds_prepared"],
                    "clouds_prepared_per_pair": th["clouds_prepared_per_pair"], "rr_normal": s.get("rr_normal"),
                    "n_errors": s["n_errors"]})
                print(json.dumps(report["runs"][-1]), flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "throughput.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = [f"{len(pairs)} pairs over {a.scans} scans (each scan in {uses.min()}-{uses.max()} pairs), "
             f"{a.workers} workers", "",
             "| engine | cloud reuse | wall s | pairs / min | worker CPU s | clouds prepared / pair | RR normal |",
             "|---|---|---|---|---|---|---|"]
    for r in report["runs"]:
        rr = "n/a" if r["rr_normal"] is None else f"{100 * r['rr_normal']:.1f} %"
        lines.append(f"| {r['engine']} | {'yes' if r['reuse'] else 'no'} | {r['wall_s']:.1f} | {r['pairs_per_min']:.1f} "
                     f"| {r['cpu_s_in_workers']:.1f} | {r['clouds_prepared_per_pair']:.2f} | {rr} |")
    (a.out / "throughput.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return report


if __name__ == "__main__":  # pragma: no cover
    main()
