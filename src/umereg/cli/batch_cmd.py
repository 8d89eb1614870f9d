"""``umereg batch``: register every pair of a list, resumably, locally or on Ray."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from umereg.cli.app import PRESET_NAMES, app, fail, parse_overrides
from umereg.errors import UmeregError


@app.command("batch")
def batch_command(
    pairs: Path = typer.Argument(..., help="pair list: .csv/.tsv (source,target[,T_init][,T_gt]), .jsonl, a KITTI "
                                            "pairs.txt, 'SOURCE TARGET' lines, or any list umereg bench reads"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder: rows.jsonl, summary.json, config.json"),
    root: Optional[Path] = typer.Option(None, help="folder the list's relative paths start from (default: the list's)"),
    preset: str = typer.Option("outdoor", help=f"one of: {', '.join(PRESET_NAMES)}"),
    engine: str = typer.Option("local", help="local (processes on this machine) or ray (umereg[ray])"),
    address: Optional[str] = typer.Option(None, help="Ray cluster address (e.g. ray://head:10001 or auto); "
                                                      "none: start a local Ray instance"),
    workers: int = typer.Option(0, help="worker processes (local) or CPUs of a local Ray instance; 0 = one per core"),
    threads: int = typer.Option(1, help="threads per worker (1 = bit-identical results on every engine)"),
    reuse: bool = typer.Option(True, "--reuse/--no-reuse", help="prepare each cloud once per worker (default) or "
                                                                  "once per pair"),
    task_size: int = typer.Option(0, help="pairs per task (0 = automatic)"),
    max_retries: int = typer.Option(2, min=0, help="reruns of a task whose worker died"),
    limit: Optional[int] = typer.Option(None, min=1, help="only the first N pairs of the list"),
    seed: int = typer.Option(0, help="random seed (results are deterministic for a seed)"),
    weights: Optional[Path] = typer.Option(None, help="learned coloring weights (.pt); default: the packaged ones"),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="override any config field, e.g. --set selection.sigma=1.0"),
    restart: bool = typer.Option(False, help="discard the rows already in --out"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Register every pair of PAIRS: one JSONL row per pair, in list order, resumable.

    Each cloud is prepared once per worker and reused by all its pairs. Rerun the same
    command after a crash or Ctrl-C: finished pairs are kept and not registered again.

    Exit codes: 0 every pair has its row (rows of pairs that failed say why: ok false,
    error; the first few are printed); 2 bad input or options; 130 interrupted."""
    from rich.console import Console

    from umereg.batch.pairs import load_batch_pairs
    from umereg.batch.runner import run_batch, summary_lines
    from umereg.config import preset as make_preset

    err = Console(stderr=True)
    try:
        if weights is not None and not weights.is_file():
            raise fail(f"weights file not found: {weights}")
        cfg = make_preset(preset).with_overrides(
            seed=seed, **{"coloring.weights": str(weights) if weights else None}, **parse_overrides(set_))
        items = load_batch_pairs(pairs, root)
        if limit is not None:
            items = items[:limit]
        summary = run_batch(items, out, cfg, engine=engine, workers=workers or None, threads_per_worker=threads,
                            address=address, reuse=reuse, task_size=task_size or None, max_retries=max_retries,
                            restart=restart, progress=not quiet, console=err,
                            list_info={"list": str(pairs), "root": str(root) if root else None, "limit": limit})
    except UmeregError as exc:
        raise fail(str(exc))
    except KeyboardInterrupt:
        raise fail(f"interrupted: the finished rows are in {out / 'rows.jsonl'}; run the same command again to "
                   "resume", code=130)
    for line in summary_lines(summary):
        typer.echo(line)
    typer.echo(str(out / "rows.jsonl"))
