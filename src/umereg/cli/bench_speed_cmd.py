"""``umereg bench-speed``: peers (umereg, KISS-Matcher + ICP, FPFH + RANSAC) timed on the same real pairs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from umereg.cli.app import app, fail
from umereg.errors import InputError, UmeregError


def _parse_pairs(value: str, seq: str) -> list[tuple[str, str, str]]:
    out = []
    for item in value.split(","):
        item = item.strip()
        if not item:
            continue
        src, sep, tgt = item.partition(":")
        if not sep or not src.strip() or not tgt.strip():
            raise InputError(f"--pairs expects SRC:TGT frames separated by commas (e.g. 5:0,15:0), got {item!r}")
        out.append((seq, src.strip(), tgt.strip()))
    return out


@app.command("bench-speed")
def bench_speed_command(
    root: Optional[Path] = typer.Option(None, help="KITTI folder holding pairs.txt and sequences/ (default ../shared/data/kitti)"),
    methods: str = typer.Option("umereg,kiss-matcher,fpfh-ransac", help="comma-separated methods of 'umereg bench'"),
    pairs: str = typer.Option("5:0,15:0", help="comma-separated SRC:TGT frames of --sequence, rows of pairs.txt"),
    sequence: str = typer.Option("00", help="sequence of --pairs"),
    all_pairs: bool = typer.Option(False, "--all", help="every pair of pairs.txt (21 for ../shared/data/kitti)"),
    runs: int = typer.Option(3, help="timed registrations per pair and method, after the warm-up"),
    warmup: int = typer.Option(1, help="warm-up registrations (first pair) per method, not timed; 0 = none"),
    threads: int = typer.Option(2, help="threads every method may use (env thread counts, n_threads, CPU affinity)"),
    no_pin: bool = typer.Option(False, "--no-pin", help="do not pin each method's process to --threads cores"),
    preset: str = typer.Option("outdoor", help="outdoor | indoor | object (every method)"),
    coloring: Optional[str] = typer.Option(None, help="umereg coloring: auto | geometric | learned"),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="METHOD:KEY=VALUE option (repeatable), e.g. umereg:n_keypoints=5000"),
    seed: int = typer.Option(0, help="method seed"),
    out: Path = typer.Option(Path("runs/bench_speed"), help="folder for speed.json and speed.md"),
    pause_pids: Optional[str] = typer.Option(None, help="comma-separated pids to SIGSTOP during the measurement (SIGCONT after, always)"),
    pause_tree: bool = typer.Option(False, help="also pause the descendants of --pause-pids"),
    timeout: Optional[float] = typer.Option(None, help="seconds per method before its process is killed"),
    omp_wait_policy: Optional[str] = typer.Option(
        None, help="passive | active: OMP_WAIT_POLICY of every method (passive on a loaded machine: no spin-waiting)"),
    as_json: bool = typer.Option(False, "--json", help="print the report as JSON on stdout instead of the tables"),
) -> None:
    """Time several methods on the same real KITTI pairs, one process per method: median / p90
    wall and CPU seconds, RR (1.5 deg, 0.6 m), per-stage times, peak RSS."""
    from rich.console import Console

    from umereg.benchmarks.speed import (
        kitti_pairs,
        method_specs,
        parse_method_sets,
        parse_pids,
        run_speed_benchmark,
    )

    err = Console(stderr=True)
    try:
        pl = kitti_pairs(root, _parse_pairs(pairs, sequence), all_pairs=all_pairs)
        names = [m.strip() for m in methods.split(",") if m.strip()]
        specs = method_specs(names, preset=preset, coloring=coloring, sets=parse_method_sets(set_), seed=seed)
        pids = parse_pids(pause_pids)
        report = run_speed_benchmark(pl, specs, out, threads=threads, runs=runs, warmup=warmup, pin=not no_pin,
                                     pause_pids=pids, pause_tree=pause_tree, timeout=timeout,
                                     omp_wait_policy=omp_wait_policy,
                                     log=lambda msg: err.print(msg, highlight=False, soft_wrap=True))
    except UmeregError as exc:
        raise fail(str(exc))
    except KeyboardInterrupt:
        raise fail("interrupted", code=130)
    if as_json:
        from umereg.benchmarks.summary import json_clean

        typer.echo(json.dumps(json_clean(report), indent=2))
    else:
        typer.echo((out / "speed.md").read_text())
    err.print(f"report in {out}/speed.json and {out}/speed.md", highlight=False)
    failed = [k for k, v in report["methods"].items() if v.get("error")]
    if failed and len(failed) == len(report["methods"]):
        raise fail(f"every method failed: {', '.join(failed)}")
