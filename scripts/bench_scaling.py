"""Seconds and peak memory of io -> SEM vs the number of points, 30 k to 10 M (docs/timings.md,
"Maps and large clouds").

    .venv/bin/python scripts/bench_scaling.py [--sizes 30000 100000 ...] [--repeat 3]
        [--json runs/scaling.json] [--png docs/img/timings_vs_points.png] [--plot-only]
        [--omp-wait-policy passive]
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_scaling.py --scan-to-map 3 --json runs/scan_to_map.json

Maps are simulated HDL-64 sweeps merged along a trajectory (plus the real six-scan KITTI
map when ../shared/data/kitti is there), shuffled, at UTM offsets; each size runs in a
fresh process (its own peak RSS). See ``umereg.benchmarks.scaling``.
"""

import argparse
import json
from pathlib import Path

from umereg.benchmarks.scaling import DEFAULT_SIZES, plot_scaling, run_scaling, time_scan_to_map

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=list(DEFAULT_SIZES))
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per size up to 2 M points (best is kept)")
    ap.add_argument("--kitti", type=Path, default=ROOT.parent / "shared/data/kitti")
    ap.add_argument("--work", type=Path, default=ROOT / ".cache/scaling", help="map files (.npy) and the sweep cache")
    ap.add_argument("--json", type=Path, default=ROOT / "runs/scaling.json")
    ap.add_argument("--png", type=Path, default=ROOT / "docs/img/timings_vs_points.png")
    ap.add_argument("--omp-wait-policy", default=None, help="OMP_WAIT_POLICY for the measured processes (e.g. passive)")
    ap.add_argument("--plot-only", action="store_true", help="redraw the plot from --json")
    ap.add_argument("--scan-to-map", type=int, default=0, metavar="RUNS",
                    help="instead: register KITTI 00 frame 15 against the six-scan map RUNS times (per stage)")
    args = ap.parse_args()
    if args.scan_to_map:
        recs = time_scan_to_map(args.kitti, runs=args.scan_to_map)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(recs, indent=1))
        return
    if args.plot_only:
        result = json.loads(args.json.read_text())
    else:
        result = run_scaling(args.sizes, out_json=args.json, work_dir=args.work,
                             kitti_root=args.kitti if args.kitti.is_dir() else None, repeat=args.repeat,
                             omp_wait_policy=args.omp_wait_policy)
    print(f"{'map':8s} {'points':>10s} {'SEM pts':>8s} {'io s':>6s} {'SEM wall':>8s} {'SEM cpu':>8s} "
          f"{'prep wall':>9s} {'prep cpu':>8s} {'peak MB':>8s} {'load':>5s}")
    for r in result["records"]:
        if "error" in r:
            print(r["kind"], r["size"], "ERROR", r["error"][-300:])
            continue
        print(f"{r['kind']:8s} {r['n_points']:10d} {r['n_sem']:8d} {r['io_wall']:6.2f} {r['sem_wall']:8.2f} "
              f"{r['sem_cpu']:8.2f} {r['prep_wall']:9.2f} {r['prep_cpu']:8.2f} {r['peak_rss_mb']:8.0f} "
              f"{r['loadavg'][0]:5.1f}")
    print("plot:", plot_scaling(result, args.png))


if __name__ == "__main__":
    main()
