"""``umereg demo``: register a realistic simulated LiDAR pair end to end."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from umereg.cli.app import app, fail
from umereg.errors import UmeregError


@app.command("demo")
def demo_command(
    yaw: float = typer.Option(120.0, help="relative yaw between the two scans (degrees)"),
    distance: float = typer.Option(20.0, help="distance between the two sensor poses (m)"),
    seed: int = typer.Option(7, help="world and sampling seed"),
    coloring: Optional[str] = typer.Option(None, help="auto | learned | geometric"),
    out: Path = typer.Option(Path("demo_out"), help="folder for the aligned pair (PLY, PNG) and the run's config"),
) -> None:
    """Simulate a scan pair, register it, print the transform and its error against ground truth."""
    from umereg.cli.startup import light_cached_loads, load_cython_blas_alone

    load_cython_blas_alone()  # the start-up shortcuts of umereg register (umereg.cli.startup)
    light_cached_loads()
    from umereg.demo import run_demo

    try:
        run_demo(yaw_deg=yaw, distance_m=distance, seed=seed, coloring=coloring, out_dir=out)
    except UmeregError as exc:
        raise fail(str(exc))
