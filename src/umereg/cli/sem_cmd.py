"""``umereg sem``: run the Sampling Equalizer Module on one cloud and report / save it."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer

from umereg.cli.app import app, fail
from umereg.errors import UmeregError


@app.command("sem")
def sem_command(
    cloud: Path = typer.Argument(..., help="input cloud (.bin KITTI, .pcd.bin nuScenes, .pcd, .ply, .npy, ...)"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="write the SEM points (.ply or .npy)"),
    method: str = typer.Option("auto", help="auto | range_image | mls | poisson | voxel | none"),
    preset: str = typer.Option("outdoor", help="outdoor | indoor | object: sets the voxel size rho"),
    voxel_size: Optional[float] = typer.Option(None, help="rho in metres (overrides the preset)"),
    no_ring: bool = typer.Option(False, "--no-ring", help="ignore a ring field in the file (recover beams instead)"),
    as_json: bool = typer.Option(False, "--json", help="print the report as JSON"),
) -> None:
    """Equalize the sampling of one cloud (method.md 1.1) and print what it did."""
    import numpy as np

    from umereg.config import preset as get_preset
    from umereg.io import read_cloud
    from umereg.sem import equalize, resolve_method
    from umereg.sem.quality import coverage, spacing_cv

    try:
        cfg = get_preset(preset).sem
        overrides = {"method": method}
        if voxel_size is not None:
            overrides["voxel_size"] = voxel_size
        cfg = _with(cfg, overrides)
        data = read_cloud(cloud)
        pts = data.points
        finite = np.isfinite(pts).all(axis=1)
        pts = pts[finite]
        ring = None if no_ring else data.attributes.get("ring")
        if ring is not None:
            ring = ring[finite]
        resolved, info = resolve_method(pts, cfg, ring)
        t0 = time.perf_counter()
        sem = equalize(pts, cfg, ring=ring)
        dt = time.perf_counter() - t0
        report = {
            "input": str(cloud),
            "points_in": int(len(pts)),
            "points_out": int(len(sem)),
            "method": cfg.method,
            "resolved_method": resolved,
            "beams": None if info is None else {"n": info.n_beams, "source": info.source},
            "voxel_size": cfg.voxel_size,
            "seconds": round(dt, 4),
            "coverage_2rho": round(coverage(pts, sem, cfg.voxel_size), 4) if resolved != "none" else 1.0,
            "spacing_cv": round(spacing_cv(sem), 4) if len(sem) > 1 else None,
        }
        if out is not None:
            _write(out, sem)
            report["output"] = str(out)
    except UmeregError as exc:
        raise fail(str(exc)) from None
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    else:
        beams = report["beams"]
        extra = f", {beams['n']} beams from {beams['source']}" if beams else ""
        typer.echo(
            f"{report['input']}: {report['points_in']} -> {report['points_out']} points, "
            f"method {report['method']} -> {report['resolved_method']}{extra}, rho {report['voxel_size']} m, "
            f"{report['seconds'] * 1000:.0f} ms; coverage(2 rho) {report['coverage_2rho']}, "
            f"NN-spacing CV {report['spacing_cv']}"
            + (f"; wrote {out}" if out is not None else "")
        )


def _with(cfg, overrides: dict):
    from pydantic import ValidationError

    from umereg.errors import InputError

    try:
        return type(cfg).model_validate({**cfg.model_dump(), **overrides})
    except ValidationError as exc:
        first = exc.errors()[0]
        raise InputError(f"invalid option sem.{'.'.join(str(p) for p in first['loc'])}: {first['msg']}") from None


def _write(path: Path, pts) -> None:
    import numpy as np

    from umereg.errors import InputError

    suffix = path.suffix.lower()
    if suffix == ".npy":
        np.save(path, np.asarray(pts, dtype=np.float64))
    elif suffix == ".ply":
        from umereg.io import write_ply

        write_ply(path, pts)
    else:
        raise InputError(f"--out must end in .ply or .npy, got {path.name!r}")
