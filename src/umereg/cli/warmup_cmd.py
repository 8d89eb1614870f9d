"""``umereg warmup``: compile every numba kernel once, into the on-disk cache."""

from __future__ import annotations

import json

import typer

from umereg.cli.app import app


@app.command("warmup")
def warmup_command(
    quick: bool = typer.Option(False, "--quick", help="only the outdoor LiDAR path (skip shuffled scans, indoor, object)"),
    force: bool = typer.Option(False, "--force", help="run the steps even when the cache is up to date"),
    as_json: bool = typer.Option(False, "--json", help="print the report as one JSON object (no progress lines)"),
) -> None:
    """Compile the numba kernels ahead of time (run once after install; a second run is fast).

    Registers small synthetic clouds through every code path (simulated LiDAR pair, outdoor
    preset; shuffled scans; unorganised clouds with the outdoor, indoor and object presets)
    so the first real registration loads machine code instead of compiling it. Returns at
    once when an earlier warm-up cached every kernel and no kernel source changed since.
    """
    from umereg.warmup import warmup

    report = warmup(log=None if as_json else typer.echo, full=not quick, force=force)
    if as_json:
        typer.echo(json.dumps(report.to_dict()))
