"""``umereg bench``, ``umereg compare`` and ``umereg make-benchmark``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from umereg.cli.app import app, fail
from umereg.errors import InputError, UmeregError


def _parse_sets(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def _csv(value: str | None) -> list[str] | None:
    if value is None:
        return None
    return [v.strip() for v in value.split(",") if v.strip()]


@app.command("bench")
def bench_command(
    dataset: str = typer.Option(..., help="kitti | nuscenes | 3dmatch | synthetic | pairs"),
    benchmark: str = typer.Option(..., help="list file or name (synthetic: kitti | rotkitti | lokitti | consecutive | tilted | fov | beams32 | beams16)"),
    root: Optional[Path] = typer.Option(None, help="dataset root (KITTI: the folder holding sequences/); synthetic: the cache"),
    out: Path = typer.Option(..., help="run directory (results.jsonl, summary.json, plots); reruns resume"),
    method: str = typer.Option("umereg", help="umereg | fpfh-ransac | identity | a registered method"),
    preset: Optional[str] = typer.Option(None, help="outdoor | indoor | object (default: indoor for 3dmatch, else outdoor)"),
    coloring: Optional[str] = typer.Option(None, help="umereg coloring: auto | geometric | learned"),
    weights: Optional[Path] = typer.Option(None, help="umereg learned coloring weights (.pt)"),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="method option KEY=VALUE (repeatable), e.g. n_keypoints=5000"),
    seed: int = typer.Option(0, help="method seed"),
    limit: Optional[int] = typer.Option(None, help="only the first N pairs (of the --every selection)"),
    every: int = typer.Option(1, help="every K-th pair only (a stratified subset of lists sorted by bin)"),
    rotations: int = typer.Option(0, help="also register each pair with its source turned by N random rotations (uniform on SO(3), seeded per pair)"),
    rotation_deg: Optional[float] = typer.Option(None, help="with --rotations: turn about a random axis by this angle instead of uniformly"),
    workers: int = typer.Option(1, help="parallel worker processes (each gets threads // workers)"),
    threads: int = typer.Option(0, help="total CPU threads, 0 = all cores"),
    engine: str = typer.Option("local", help="local (worker processes here) or ray (umereg[ray]; as umereg batch)"),
    address: Optional[str] = typer.Option(None, help="Ray cluster address (with --engine ray); none: a local instance"),
    poses: Optional[Path] = typer.Option(None, help="folder of SemanticKITTI poses XX.txt (when not under ROOT)"),
    lists: Optional[Path] = typer.Option(None, help="folder of benchmark lists (UMERegRobust .npy, 3DMatch gt_logs, ...)"),
    gt: str = typer.Option("list", help="KITTI lists: ground truth from the 'list' or recomputed from 'poses'"),
    only_existing: bool = typer.Option(False, help="skip pairs whose scan files are missing"),
    restart: bool = typer.Option(False, help="discard the results already in --out"),
    no_plots: bool = typer.Option(False, "--no-plots", help="skip the PNG plots"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Run a registration method over a benchmark and report RR, mRRE, mRTE, times (resumable)."""
    from rich.console import Console

    from umereg.benchmarks.runner import open_benchmark, run_benchmark
    from umereg.benchmarks.summary import summary_table

    err = Console(stderr=True)
    try:
        pairs = open_benchmark(dataset, benchmark, root, poses, lists, gt, only_existing=only_existing)
        if len(pairs) == 0:
            raise InputError(f"benchmark {benchmark!r} holds no pairs")
        if rotation_deg is not None and not rotations:
            raise InputError("--rotation-deg needs --rotations N")
        if rotations:
            from umereg.datasets.rotations import with_source_rotations

            pairs = with_source_rotations(pairs, rotations, angle_deg=rotation_deg)
        overrides = _parse_sets(set_)
        if weights is not None:
            if not weights.is_file():
                raise InputError(f"weights file not found: {weights}")
            overrides["coloring.weights"] = str(weights)
        options = {"preset": preset or ("indoor" if dataset == "3dmatch" else "outdoor"), "coloring": coloring,
                   "overrides": overrides, "seed": seed}
        info = {"kind": dataset, "benchmark": benchmark, "root": str(root) if root else None}
        summary = run_benchmark(pairs, method, out, options, limit=limit, every=every, workers=workers, threads=threads or None,
                                dataset_kind=dataset, info=info, restart=restart, progress=not quiet,
                                plots=not no_plots, console=err, engine=engine, address=address)
    except UmeregError as exc:
        raise fail(str(exc))
    Console().print(summary_table([summary], [method], title=f"{method} on {pairs.name} ({summary['n_pairs']} pairs)"))
    err.print(f"results in {out} (summary.json, results.jsonl{'' if no_plots else ', cre_cdf.png, errors_scatter.png'})",
              highlight=False)


@app.command("compare")
def compare_command(
    runs: List[Path] = typer.Argument(..., help="run directories written by 'umereg bench'"),
    out: Optional[Path] = typer.Option(None, help="CRE CDF plot path (default: compare_cre_cdf.png here)"),
    labels: Optional[str] = typer.Option(None, help="comma-separated column labels"),
    as_json: bool = typer.Option(False, "--json", help="print the summaries as one JSON object"),
) -> None:
    """Lay several benchmark runs side by side: one table, one CRE CDF plot."""
    from rich.console import Console
    from umereg.benchmarks.runner import compare_runs

    try:
        table, summaries, png = compare_runs(runs, out or Path("compare_cre_cdf.png"), _csv(labels))
    except UmeregError as exc:
        raise fail(str(exc))
    if as_json:
        typer.echo(json.dumps({str(r): s for r, s in zip(runs, summaries)}, indent=2))
        return
    Console().print(table)
    Console(stderr=True).print(f"CRE CDF: {png}", highlight=False)


@app.command("make-benchmark")
def make_benchmark_command(
    dataset: str = typer.Option(..., help="kitti | nuscenes (a KITTI-layout dataset with poses) | synthetic | indoor (the synthetic 3DMatch / 3DLoMatch-style lists)"),
    root: Optional[Path] = typer.Option(None, help="dataset root (holds sequences/); synthetic, indoor: where to build"),
    out: Optional[Path] = typer.Option(None, help="output folder for the lists (default ROOT/benchmarks)"),
    kinds: str = typer.Option("kitti,rotkitti,lokitti", help="comma-separated: kitti, rotkitti, lokitti, consecutive"),
    sequences: Optional[str] = typer.Option(None, help="comma-separated sequences (default: all; KITTI test: 08,09,10)"),
    poses: Optional[Path] = typer.Option(None, help="folder of poses XX.txt when not under ROOT"),
    seed: int = typer.Option(0, help="sampling seed"),
    augment_rotation: bool = typer.Option(False, help="fill short rotation bins by rotating the source about z"),
    rot_counts: str = typer.Option("200,100,100,100,100", help="pairs per rotation bin [30,60) ... [150,180]"),
    lo_count: int = typer.Option(500, help="low-overlap pairs"),
    prefix: str = typer.Option("", help="prefix of the list names"),
    no_overlap: bool = typer.Option(False, "--no-overlap", help="do not measure every pair's overlap (faster)"),
    rebuild: bool = typer.Option(False, help="synthetic: rebuild even when cached"),
) -> None:
    """Build KITTI / RotKITTI / LoKITTI-style problem lists (or the fixed synthetic benchmark)."""
    from rich.console import Console

    err = Console(stderr=True)
    try:
        if dataset == "synthetic":
            from umereg.benchmarks.synthetic import ensure_synthetic_benchmark, spec_for_lists

            # --kinds tilted,fov,beams32,beams16 builds the hard benchmark (synthetic_hard_v1)
            spec = spec_for_lists(_csv(kinds))
            path = ensure_synthetic_benchmark(root, rebuild=rebuild, console=err, spec=spec)
            man = json.loads((path / "manifest.json").read_text())
            Console().print_json(json.dumps({"root": str(path), "lists": man.get("lists"),
                                             "composition": man.get("composition")}))
            return
        if dataset == "indoor":
            _make_indoor_lists(root, rebuild, err)
            return
        if dataset not in ("kitti", "nuscenes"):
            raise InputError("--dataset must be kitti, nuscenes, synthetic or indoor")
        if root is None:
            raise InputError("--root is required")
        from umereg.benchmarks.builders import make_benchmarks
        from umereg.datasets import KittiOdometry, nuscenes_layout

        odo = nuscenes_layout(root, poses) if dataset == "nuscenes" else KittiOdometry(root, poses)
        try:
            counts = [int(c) for c in rot_counts.split(",")]
        except ValueError:
            raise InputError(f"--rot-counts must be 5 integers, got {rot_counts!r}") from None
        if len(counts) != 5:
            raise InputError(f"--rot-counts must be 5 integers, got {rot_counts!r}")
        paths = make_benchmarks(odo, out or root / "benchmarks", kinds=_csv(kinds) or [], sequences=_csv(sequences),
                                seed=seed, augment_rotation=augment_rotation, measure_overlap=not no_overlap,
                                prefix=prefix, rot_counts=counts, lo_count=lo_count)
    except UmeregError as exc:
        raise fail(str(exc))
    for kind, p in paths.items():
        man = json.loads(p.with_name(p.name.replace(".jsonl", ".manifest.json")).read_text())
        err.print(f"{kind}: {man['n_pairs']} pairs -> {p}", highlight=False)
        if "composition" in man:
            err.print(f"  composition: {json.dumps(man['composition'])}", highlight=False)


def _make_indoor_lists(root: Optional[Path], rebuild: bool, err) -> None:
    """The fixed synthetic 3DMatch / 3DLoMatch-style lists (umereg.sim.indoor.lists), built
    once into ROOT (default $UMEREG_CACHE/indoor_lists_v1) and reused."""
    from rich.console import Console

    from umereg.benchmarks.synthetic import default_cache_dir
    from umereg.sim.indoor.lists import build_indoor_lists

    path = Path(root).expanduser() if root is not None else default_cache_dir("indoor_lists_v1")
    manifest = path / "lists.json"
    if manifest.is_file() and not rebuild:
        err.print(f"indoor lists already built in {path} (--rebuild to build them again)", highlight=False)
        info = json.loads(manifest.read_text())
    else:
        err.print(f"simulating the held-out rooms into {path} (about 2.5 min on two cores)", highlight=False)
        info = build_indoor_lists(path)
    Console().print_json(json.dumps({"root": str(path), "lists": {k: v.get("total") for k, v in info["lists"].items()}}))
    err.print(f"run them: umereg bench --dataset 3dmatch --root {path} --benchmark 3DMatch|3DLoMatch --out RUN",
              highlight=False)
