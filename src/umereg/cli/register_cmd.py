"""``umereg register SOURCE TARGET``: register two point-cloud files.

Exit codes: 0 registered; 2 bad input (one ``error:`` line on stderr); 4 registered and
printed, but ``p_correct`` is below ``--min-p`` (or unknown: the preset ships no trust
coefficients) - the answer should not be used unchecked.
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path
from typing import Optional

import typer

from umereg.cli.app import PRESET_NAMES, app, fail, parse_overrides
from umereg.errors import UmeregError

EXIT_LOW_TRUST = 4  # registered, but p_correct < --min-p


def _format_matrix(T: "np.ndarray") -> str:
    return "\n".join("  ".join(f"{v: .6f}" for v in row) for row in T)


@app.command("register")
def register_command(
    source: Path = typer.Argument(..., help="source cloud (moved into the target frame)"),
    target: Path = typer.Argument(..., help="target cloud"),
    preset: str = typer.Option("outdoor", help=f"one of: {', '.join(PRESET_NAMES)}"),
    weights: Optional[Path] = typer.Option(None, help="learned coloring weights (.pt); default: the packaged ones"),
    coloring: Optional[str] = typer.Option(None, help="auto | learned | geometric"),
    seed: int = typer.Option(0, help="random seed (results are deterministic for a seed)"),
    threads: int = typer.Option(0, help="CPU threads, 0 = all"),
    as_json: bool = typer.Option(False, "--json", help="print exactly one JSON object on stdout"),
    out_aligned: Optional[Path] = typer.Option(None, help="write the source, moved into the target frame, as PLY"),
    out_transform: Optional[Path] = typer.Option(None, help="write T_target_source (.json, or .txt KITTI 3x4)"),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="override any config field, e.g. --set selection.sigma=1.0"),
    min_p: Optional[float] = typer.Option(
        None, "--min-p", min=0.0, max=1.0,
        help="exit with code 4 (after printing the result) when p_correct, the probability that the answer is "
             "right, is below this (or unknown)"),
) -> None:
    """Register SOURCE into TARGET and print T_target_source (maps source points into the target frame).

    Exit code 4: registered, but p_correct < --min-p (docs/confidence.md)."""
    from umereg.cli.startup import light_cached_loads, load_cython_blas_alone

    # before the first numba kernel: 0.13-0.3 s and ~0.2 s less start-up (docs/timings.md)
    load_cython_blas_alone()
    light_cached_loads()
    from rich.console import Console

    import umereg
    from umereg.config import preset as make_preset
    from umereg.geometry import transform_points
    from umereg.io import read_points, write_ply, write_transform

    err = Console(stderr=True)
    try:
        cfg = make_preset(preset).with_overrides(
            seed=seed,
            n_threads=threads,
            **{"coloring.weights": str(weights) if weights else None, "coloring.kind": coloring},
            **parse_overrides(set_),
        )
        if weights is not None and not weights.is_file():
            raise umereg.InputError(f"weights file not found: {weights}")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            src = read_points(source)
            tgt = read_points(target)
            with err.status("registering", spinner="dots") as status:
                result = umereg.register(
                    src, tgt, config=cfg, progress=lambda stage: status.update(f"registering: {stage}")
                )
        _assess(result, cfg)
        for w in caught:
            err.print(f"[yellow]warning:[/] {w.message}", highlight=False, soft_wrap=True)
        if out_aligned is not None:
            write_ply(out_aligned, transform_points(result.T_target_source, src))
            cfg.save(out_aligned.with_suffix(".config.json"))
        if out_transform is not None:
            write_transform(out_transform, result.T_target_source, score=result.score, confidence=result.confidence)
            cfg.save(out_transform.with_suffix(".config.json"))
    except UmeregError as exc:
        raise fail(str(exc))
    except MemoryError:
        raise fail("out of memory: try fewer keypoints (e.g. a smaller --preset) or a coarser cloud")

    if as_json:
        sys.stdout.write(json.dumps({"source": str(source), "target": str(target), **result.to_dict()}) + "\n")
        _check_min_p(result, min_p, err)
        return
    out = Console()
    out.print(f"[bold]T_target_source[/] ({source.name} -> {target.name}):")
    out.print(_format_matrix(result.T_target_source), highlight=False)
    # one plain line: a table's headers get cut ("confid…") on narrow or piped terminals
    out.print(f"score {result.score:.4g}  confidence {result.confidence:.2f}  fitness {result.fitness:.2f}  "
              f"hypotheses {result.n_hypotheses}  passes {result.info.get('passes', 1)}  "
              f"time {result.timings.get('total', float('nan')):.2f} s", highlight=False)
    stages = ", ".join(f"{k} {v:.2f}" for k, v in result.timings.items() if k not in ("total",))
    out.print(f"[dim]stages (s): {stages}[/]", highlight=False)
    p_text = "n/a" if result.p_correct != result.p_correct else f"{result.p_correct:.3f}"
    from umereg.trust import criterion

    out.print(f"p_correct {p_text} (probability the answer is {criterion(cfg.preset)}), verdict "
              f"[bold]{result.verdict}[/]", highlight=False)
    if result.verdict == "fail":
        out.print("[yellow]verdict fail: the evidence says this answer is most likely wrong[/]")
    elif result.verdict == "uncertain":
        out.print("[yellow]verdict uncertain: check this result before using it[/]")
    elif result.verdict == "unknown" and result.confidence < 0.3:
        out.print("[yellow]low confidence: the best hypotheses disagree; the result may be wrong[/]")
    _check_min_p(result, min_p, err)


def _assess(result, cfg) -> None:
    """Fill p_correct / verdict from the result's signals when the pipeline has not."""
    if result.p_correct == result.p_correct or not result.info.get("signals"):
        return
    from umereg.trust import assess

    result.p_correct, result.verdict = assess(result.info["signals"], result.info.get("passes", 1), cfg)


def _check_min_p(result, min_p: Optional[float], err) -> None:
    if min_p is None:
        return
    p = result.p_correct
    if p != p:
        err.print(f"[yellow]p_correct is unknown (no trust coefficients for this preset): below --min-p {min_p:g}[/]",
                  highlight=False)
        raise typer.Exit(EXIT_LOW_TRUST)
    if p < min_p:
        err.print(f"[yellow]p_correct {p:.3f} < --min-p {min_p:g}: exit code {EXIT_LOW_TRUST}[/]", highlight=False)
        raise typer.Exit(EXIT_LOW_TRUST)
