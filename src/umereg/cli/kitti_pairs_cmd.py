"""``umereg bench-kitti-pairs``: the real KITTI pairs, as given, yawed and in hard variants."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from umereg.cli.app import app, fail, parse_overrides
from umereg.errors import InputError, UmeregError


@app.command("bench-kitti-pairs")
def bench_kitti_pairs_command(
    out: Path = typer.Option(..., help="output folder (results.jsonl, summary.json, config.json)"),
    root: Path = typer.Option(Path("../shared/data/kitti"), help="KITTI folder holding pairs.txt and sequences/"),
    yaw_trials: int = typer.Option(1, help="random yaws in [30, 180] deg per pair, besides the pair as given (5: 126 problems)"),
    variant: str = typer.Option("none", help="none | fov180 (source cut to a 180 deg view) | tilt15 (source tilted 15 deg)"),
    variant_seed: int = typer.Option(0, help="seed of the variant's random draws"),
    preset: str = typer.Option("outdoor", help="outdoor | indoor | object"),
    coloring: Optional[str] = typer.Option(None, help="auto | learned | geometric (default: the preset's)"),
    weights: Optional[Path] = typer.Option(None, help="learned coloring weights (.pt); default: the packaged ones"),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="override any config field, e.g. --set n_threads=1"),
    limit: int = typer.Option(0, help="only the first N pairs of pairs.txt (0: all)"),
    quiet: bool = typer.Option(False, help="no progress bar and no per-problem lines"),
) -> None:
    """Register the pairs of ROOT/pairs.txt as given and yawed (optionally cut or tilted) and report RR by group."""
    from rich.console import Console
    from rich.progress import track

    from umereg.benchmarks.kitti_pairs import run
    from umereg.config import preset as make_preset

    err = Console(stderr=True)
    try:
        if weights is not None and not weights.is_file():
            raise InputError(f"weights file not found: {weights}")
        if limit < 0:
            raise InputError(f"--limit must be >= 0, got {limit}")
        cfg = make_preset(preset).with_overrides(
            **{"coloring.kind": coloring, "coloring.weights": str(weights) if weights else None},
            **parse_overrides(set_))
        summary = run(root, out, cfg, yaw_trials=yaw_trials, variant=variant, variant_seed=variant_seed, limit=limit,
                      command=" ".join(["umereg", *sys.argv[1:]]),
                      progress=None if quiet else (lambda xs: track(xs, description="registering", console=err)),
                      log=None if quiet else (lambda msg: err.print(msg, highlight=False)))
    except UmeregError as exc:
        raise fail(str(exc))
    groups = [g for g in ("as_given", "yawed", "all", "frame15") if g in summary]
    for g in groups:
        s = summary[g]
        typer.echo(f"{g:9s} {s['n_pairs']:4d} problems: RR normal {100 * s['rr_normal']:5.1f} %, strict "
                   f"{100 * s['rr_strict']:5.1f} %, before ICP {100 * s['rr_normal_coarse']:5.1f} %, "
                   f"median {s['median_time_s']:.2f} s")
    err.print(f"results in {out} (summary.json, results.jsonl, config.json)", highlight=False)
