"""``umereg train``: train (or continue training) the learned coloring network."""

from __future__ import annotations

from pathlib import Path

import typer

from umereg.cli.app import app, fail, parse_overrides
from umereg.errors import InputError, UmeregError


@app.command("train")
def train(
    config: Path = typer.Option(..., "--config", "-c", help="Training config JSON (e.g. configs/train_outdoor.json)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder: checkpoints, log.jsonl, weights, curves."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/last.pt (same config; steps may grow)."),
    set_: list[str] = typer.Option(None, "--set", help="Override a config field, e.g. --set steps=2000 --set data.n_pairs=50."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar (plain log lines instead)."),
) -> None:
    """Train the coloring network on simulated LiDAR or indoor pairs with the UME losses (docs/training.md)."""
    from umereg.errors import require_torch

    try:
        require_torch("umereg train")
    except UmeregError as exc:
        raise fail(str(exc)) from exc
    from umereg.training.config import load_train_config

    try:
        cfg = load_train_config(config, parse_overrides(set_))
    except UmeregError as exc:
        raise fail(str(exc)) from exc
    if out.exists() and not out.is_dir():
        raise fail(f"{out} exists and is not a directory")

    from umereg.training.train import train as run_training

    try:
        res = run_training(cfg, out, resume=resume, progress=None if not quiet else False)
    except InputError as exc:
        raise fail(str(exc)) from exc
    typer.echo(f"step {res['step']} ({res['stop']}), {res['wall_s'] / 60:.1f} min; weights {Path(res['out']) / 'weights_last.pt'}")
