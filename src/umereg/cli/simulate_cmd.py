"""``umereg simulate``: write a simulated LiDAR sequence in the KITTI odometry layout."""

from __future__ import annotations

import re
import time
from pathlib import Path

import typer

from umereg.cli.app import app, fail
from umereg.errors import InputError

_SENSOR_NAMES = ("hdl64", "hdl32", "vlp16")


@app.command("simulate")
def simulate(
    out_dir: Path = typer.Argument(..., help="Output root: writes OUT_DIR/sequences/XX/... and OUT_DIR/poses/XX.txt."),
    frames: int = typer.Option(..., "--frames", "-n", help="Number of scans (about 1 m apart)."),
    sensor: str = typer.Option("hdl64", "--sensor", help="LiDAR: hdl64 (KITTI), hdl32 (nuScenes) or vlp16."),
    seed: int = typer.Option(0, "--seed", help="Simulation seed (trajectory, sensor noise)."),
    world: int = typer.Option(0, "--world", help="World seed (the procedural city)."),
    sequence: str = typer.Option("00", "--sequence", help="Sequence name, 2-4 digits."),
    revisit: bool = typer.Option(False, "--revisit", help="A drive that revisits places (a route chosen for it) and "
                                                          "a drifting odometry.txt beside the scans: input for "
                                                          "'umereg loops'."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Simulate a drive through a procedural city and write KITTI-style scans, poses and calib."""
    if frames < 1:
        raise fail(f"--frames must be at least 1, got {frames}")
    if frames > 100000:
        raise fail(f"--frames must be at most 100000, got {frames}")
    if sensor.strip().lower() not in _SENSOR_NAMES:
        raise fail(f"--sensor must be one of {', '.join(_SENSOR_NAMES)}, got {sensor!r}")
    if seed < 0:
        raise fail(f"--seed must be non-negative, got {seed}")
    if world < 0:
        raise fail(f"--world must be non-negative, got {world}")
    if not re.fullmatch(r"[0-9]{2,4}", sequence):
        raise fail(f"--sequence must be 2-4 digits like 00, got {sequence!r}")
    if out_dir.exists() and not out_dir.is_dir():
        raise fail(f"{out_dir} exists and is not a directory")

    from umereg.sim import simulate_sequence  # heavy (numba): import only when used

    t0 = time.perf_counter()
    try:
        if revisit:
            from umereg.sim.revisit import simulate_revisit_sequence

            seq_dir = simulate_revisit_sequence(out_dir, frames=frames, sensor=sensor.strip().lower(), world_seed=world,
                                                sequence=sequence, progress=not quiet)
        else:
            seq_dir = simulate_sequence(out_dir, frames=frames, sensor=sensor.strip().lower(), world_seed=world,
                                        seed=seed, sequence=sequence, progress=not quiet)
    except InputError as exc:
        raise fail(str(exc)) from exc
    elapsed = time.perf_counter() - t0
    typer.echo(str(seq_dir))
    typer.echo(f"{frames} scans in {elapsed:.1f} s: {elapsed / frames:.2f} s per scan "
               f"(sensor {sensor.strip().lower()}, world {world}, seed {seed}; includes world generation)")
