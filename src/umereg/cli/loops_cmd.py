"""``umereg loops``: verify loop-closure candidates of a sequence, write pose-graph edges."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from umereg.cli.app import PRESET_NAMES, app, fail, parse_overrides
from umereg.errors import UmeregError


@app.command("loops")
def loops_command(
    seq_dir: Path = typer.Argument(..., help="sequence folder: SEQ_DIR/velodyne/* (KITTI layout) or point files"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder (loops.g2o, loops.csv, loops.json, batch/)"),
    poses: Optional[Path] = typer.Option(None, help="odometry poses, one per scan: KITTI 3x4 lines or TUM"),
    calib: Optional[Path] = typer.Option(None, help="KITTI calib.txt: --poses are camera-0 poses (T_velo = Tr^-1 P Tr)"),
    radius: float = typer.Option(10.0, min=0.1, help="candidates: scans whose odometry positions are this close (m)"),
    min_gap: int = typer.Option(50, min=1, help="candidates: at least this many frames apart"),
    max_per_frame: int = typer.Option(3, min=0, help="candidates: the nearest N earlier scans per scan (0 = all)"),
    stride: int = typer.Option(1, min=1, help="candidates: only every N-th later scan"),
    all_pairs_within: Optional[int] = typer.Option(
        None, min=0, help="no odometry (map merging): every pair with min-gap <= j - i <= N frames (0 = no limit)"),
    min_p: Optional[float] = typer.Option(None, "--min-p", min=0.0, max=1.0,
                                          help="accept closures with p_correct >= P (default: verdict ok)"),
    max_odometry_deg: float = typer.Option(
        20.0, min=0.0, help="reject closures whose rotation differs from the odometry's by more (deg; 0 = off)"),
    max_odometry_m: float = typer.Option(0.0, min=0.0, help="reject closures whose translation differs from the "
                                                            "odometry's by more (m; 0 = off, the default: drift)"),
    gt: Optional[Path] = typer.Option(None, help="ground-truth poses: precision / recall in evaluation.json"),
    gt_calib: Optional[Path] = typer.Option(None, help="calib.txt for --gt camera-0 poses"),
    optimize: bool = typer.Option(False, help="optimise the pose graph (gtsam, umereg[graph]); writes KITTI and TUM "
                                              "trajectories"),
    preset: str = typer.Option("outdoor", help=f"one of: {', '.join(PRESET_NAMES)}"),
    engine: str = typer.Option("local", help="local or ray"),
    address: Optional[str] = typer.Option(None, help="Ray cluster address (with --engine ray)"),
    workers: int = typer.Option(0, help="worker processes / Ray CPUs; 0 = one per core"),
    seed: int = typer.Option(0, help="random seed"),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="override any config field"),
    restart: bool = typer.Option(False, help="discard rows of an earlier run in OUT/batch"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Propose loop-closure candidates from odometry, verify them by registration, and
    write the accepted closures (g2o, CSV; optimised trajectory with --optimize).

    Resumable like `umereg batch`: rerun the same command after an interruption."""
    from rich.console import Console

    from umereg.batch.loops import verify_loops
    from umereg.config import preset as make_preset

    err = Console(stderr=True)
    try:
        cfg = make_preset(preset).with_overrides(seed=seed, **parse_overrides(set_))
        res = verify_loops(seq_dir, out, poses_path=poses, calib=calib, radius_m=radius, min_gap=min_gap,
                           max_per_frame=max_per_frame or None, stride=stride, all_pairs_within=all_pairs_within,
                           min_p=min_p, max_odometry_deg=max_odometry_deg or None,
                           max_odometry_m=max_odometry_m or None, gt_poses_path=gt, gt_calib=gt_calib, optimize=optimize, config=cfg,
                           batch_options={"engine": engine, "address": address, "workers": workers or None,
                                          "restart": restart, "console": err},
                           progress=not quiet)
    except UmeregError as exc:
        raise fail(str(exc))
    except KeyboardInterrupt:
        raise fail(f"interrupted: rerun the same command to resume ({out / 'batch' / 'rows.jsonl'})", code=130)
    th = res["batch"]["throughput"]
    speed = f"{th['pairs_per_min']:.1f} pairs/min" if th.get("pairs_per_min") else "all rows from the earlier run"
    typer.echo(f"{res['n_scans']} scans, {res['n_candidates']} candidates, {res['n_accepted']} accepted "
               f"({res['acceptance']}; {res['rejected_by_odometry_check']} rejected by the odometry check); {speed}")
    ev = res.get("evaluation")
    if ev:
        typer.echo(f"against the ground truth: precision {ev['precision']:.3f} ({ev['tp']} of {ev['n_accepted']}), "
                   f"recall {ev['recall']:.3f} of {ev['n_true_in_candidates']} true loops among the candidates")
        for name, t in ev.get("trajectory", {}).items():
            typer.echo(f"trajectory {name}: position RMSE {t['rmse_m']:.2f} m, end {t['end_m']:.2f} m")
    typer.echo(str(out / "loops.g2o"))
