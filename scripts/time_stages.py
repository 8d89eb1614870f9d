"""Per-stage timings of one real KITTI pair at the outdoor preset (docs/timings.md).

    .venv/bin/python scripts/time_stages.py [--runs 5] [--pair 000005 000000] [--set key=value ...]

Prints the median over runs of wall seconds and CPU seconds (all threads) per stage, and
the peak RSS. Run it on an otherwise idle machine for wall-clock figures.
"""

import argparse
import json
import resource
import time
import warnings
from pathlib import Path

import numpy as np

import umereg
from umereg.cli.app import parse_overrides
from umereg.config import preset
from umereg.io import read_points


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared/data/kitti")
    ap.add_argument("--pair", nargs=2, default=["000005", "000000"])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    overrides = {"coloring.kind": "geometric"}
    overrides.update(parse_overrides(args.set))
    cfg = preset("outdoor").with_overrides(**overrides)
    src = read_points(args.root / f"sequences/00/velodyne/{args.pair[0]}.bin")
    tgt = read_points(args.root / f"sequences/00/velodyne/{args.pair[1]}.bin")
    pipe = umereg.Pipeline(cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pipe.register(src, tgt)  # warm-up: numba caches, allocator
        walls, cpus = [], []
        for _ in range(args.runs):
            r = pipe.register(src, tgt)
            walls.append(r.timings)
            cpus.append(r.info["cpu_times"])
    stages = list(walls[0])
    rows = {s: (float(np.median([w[s] for w in walls])), float(np.median([c.get(s, np.nan) for c in cpus]))) for s in stages}
    load = open("/proc/loadavg").read().split()[0]
    print(f"pair {args.pair[0]} -> {args.pair[1]}, {args.runs} runs, load average at end {load}")
    print("| stage | median wall (s) | median CPU, all threads (s) |")
    print("|---|---|---|")
    for s, (w, c) in rows.items():
        print(f"| {s} | {w:.3f} | {c:.3f} |")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"peak RSS {peak:.2f} GiB; SEM points {r.info['n_sem']}, valid keypoints {r.info['n_keypoints']}")
    if args.json:
        args.json.write_text(json.dumps({"stages": rows, "peak_rss_gib": peak, "load": load, "overrides": overrides}, indent=2))


if __name__ == "__main__":
    main()
