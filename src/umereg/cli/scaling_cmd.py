"""``umereg bench-scaling``: seconds and peak memory of the input preparation vs points (maps)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from umereg.cli.app import app, fail
from umereg.errors import InputError, UmeregError

_DEFAULT_SIZES = "30000,100000,300000,1000000,2000000,5000000,10000000"


def _parse_sizes(value: str) -> list[int]:
    sizes = []
    for item in value.split(","):
        item = item.strip()
        if not item:
            continue
        try:
            n = int(float(item))
        except ValueError:
            raise InputError(f"--sizes expects point counts separated by commas (e.g. 30000,1e6), got {item!r}")
        if n < 1000:
            raise InputError(f"--sizes: a map needs at least 1000 points, got {n}")
        sizes.append(n)
    if not sizes:
        raise InputError("--sizes is empty")
    return sizes


@app.command("bench-scaling")
def bench_scaling_command(
    sizes: str = typer.Option(_DEFAULT_SIZES, help="comma-separated map sizes in points (1e6 is accepted)"),
    repeat: int = typer.Option(3, help="timed runs per size up to 2 M points (the best is kept)"),
    kitti: Path = typer.Option(Path("../shared/data/kitti"),
                               help="KITTI folder (sequences/00): adds the real six-scan map when present"),
    work: Path = typer.Option(Path(".cache/scaling"), help="map files (.npy) and the simulated-sweep cache"),
    json_out: Path = typer.Option(Path("runs/scaling.json"), "--json", help="results (read back with --plot-only)"),
    png: Path = typer.Option(Path("docs/img/timings_vs_points.png"), help="the plot of seconds and MB vs points"),
    omp_wait_policy: Optional[str] = typer.Option(None, help="OMP_WAIT_POLICY of the measured processes (e.g. passive)"),
    plot_only: bool = typer.Option(False, help="redraw the plot from --json, measure nothing"),
    scan_to_map: int = typer.Option(0, metavar="RUNS",
                                    help="instead: register KITTI 00 frame 15 against the six-scan map RUNS times (per stage)"),
) -> None:
    """Time io -> SEM -> preparation on unorganised maps of 30 k to 10 M points, each size in a fresh process.

    Maps are simulated HDL-64 sweeps merged along a trajectory (plus the real six-scan KITTI
    map when KITTI is there), shuffled, at UTM offsets (docs/timings.md, "Maps and large
    clouds"; ``umereg.benchmarks.scaling``).
    """
    from umereg.benchmarks.scaling import plot_scaling, run_scaling, time_scan_to_map

    try:
        if repeat < 1:
            raise InputError(f"--repeat must be >= 1, got {repeat}")
        if scan_to_map < 0:
            raise InputError(f"--scan-to-map must be >= 0, got {scan_to_map}")
        if scan_to_map:
            if not (kitti / "sequences" / "00").is_dir():
                raise InputError(f"--scan-to-map needs KITTI sequence 00 under {kitti} (sequences/00 not found)")
            recs = time_scan_to_map(kitti, runs=scan_to_map)
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps(recs, indent=1))
            typer.echo(f"scan-to-map: {len(recs)} records in {json_out}")
            return
        if plot_only:
            if not json_out.is_file():
                raise InputError(f"--plot-only: no results at {json_out} (run without --plot-only first)")
            try:
                result = json.loads(json_out.read_text())
                records = result["records"]
            except (ValueError, KeyError, TypeError) as exc:
                raise InputError(f"--plot-only: {json_out} is not a bench-scaling result ({exc})")
        else:
            result = run_scaling(_parse_sizes(sizes), out_json=json_out, work_dir=work,
                                 kitti_root=kitti if kitti.is_dir() else None, repeat=repeat,
                                 omp_wait_policy=omp_wait_policy)
            records = result["records"]
    except UmeregError as exc:
        raise fail(str(exc))
    typer.echo(_table(records))
    typer.echo(f"plot: {plot_scaling(result, png)}")


def _table(records: List[dict]) -> str:
    lines = [f"{'map':8s} {'points':>10s} {'SEM pts':>8s} {'io s':>6s} {'SEM wall':>8s} {'SEM cpu':>8s} "
             f"{'prep wall':>9s} {'prep cpu':>8s} {'peak MB':>8s} {'load':>5s}"]
    for r in records:
        if "error" in r:
            lines.append(f"{r['kind']:8s} {r['size']:10d} ERROR {r['error'][-300:]}")
            continue
        lines.append(f"{r['kind']:8s} {r['n_points']:10d} {r['n_sem']:8d} {r['io_wall']:6.2f} {r['sem_wall']:8.2f} "
                     f"{r['sem_cpu']:8.2f} {r['prep_wall']:9.2f} {r['prep_cpu']:8.2f} {r['peak_rss_mb']:8.0f} "
                     f"{r['loadavg'][0]:5.1f}")
    return "\n".join(lines)
