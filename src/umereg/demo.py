"""The end-to-end demo behind ``make demo`` / ``umereg demo``.

Simulates an HDL-64 scan pair in a procedural city (``umereg.sim``), applies a large
relative yaw, registers it with the outdoor preset, prints the estimate against ground
truth and writes the aligned pair (PLY), a top-down PNG and the resolved config.
Needs no data files.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

import umereg
from umereg.config import preset
from umereg.geometry import rotation_angle_deg, transform_points
from umereg.metrics import NORMAL_PRECISION, registration_errors


def plot_top_down(path: Path, source_aligned: np.ndarray, target: np.ndarray, title: str) -> None:
    """Top-down scatter of the aligned source (orange) over the target (blue)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=120)
    for pts, colour, label in ((target, "tab:blue", "target"), (source_aligned, "tab:orange", "source (aligned)")):
        sub = pts[rng.choice(len(pts), min(len(pts), 40_000), replace=False)]
        ax.scatter(sub[:, 0], sub[:, 1], s=0.2, c=colour, label=label, alpha=0.6, linewidths=0)
    ax.set_aspect("equal")
    lim = 60
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("x (m, target frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(markerscale=20, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run_demo(
    *, yaw_deg: float = 120.0, distance_m: float = 20.0, seed: int = 7, coloring: str | None = None,
    out_dir: Path = Path("demo_out"),
) -> dict:
    from umereg.io import write_ply
    from umereg.sim import simulate_pair

    console = Console()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    source, target, T_gt = simulate_pair(world_seed=seed, sensor="hdl64", distance_m=distance_m, yaw_deg=yaw_deg, seed=seed)
    t_sim = time.perf_counter() - t0
    console.print(
        f"simulated an HDL-64 pair in {t_sim:.1f} s: {len(source):,} and {len(target):,} points, "
        f"{np.linalg.norm(T_gt[:3, 3]):.1f} m apart, rotated {rotation_angle_deg(T_gt[:3, :3]):.0f} deg"
    )
    cfg = preset("outdoor").with_overrides(**{"coloring.kind": coloring})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with console.status("registering", spinner="dots") as status:
            result = umereg.register(source[:, :3], target[:, :3], config=cfg,
                                     progress=lambda stage: status.update(f"registering: {stage}"))
    for w in caught:
        console.print(f"[yellow]warning:[/] {w.message}", highlight=False)
    console.print(f"coloring: {result.info.get('coloring')}", highlight=False)
    rre, rte = registration_errors(result.T_target_source, T_gt)
    rre_c, rte_c = registration_errors(result.T_target_source_coarse, T_gt)
    ok = rre <= NORMAL_PRECISION[0] and rte <= NORMAL_PRECISION[1]

    np.set_printoptions(precision=4, suppress=True)
    console.print("[bold]estimated T_target_source[/]")
    console.print(np.array2string(result.T_target_source), highlight=False)
    console.print("[bold]ground truth[/]")
    console.print(np.array2string(T_gt), highlight=False)
    table = Table(header_style="bold")
    for col in ("", "RRE (deg)", "RTE (m)"):
        table.add_column(col)
    table.add_row("coarse (RTUME + PC-FCHT)", f"{rre_c:.3f}", f"{rte_c:.3f}")
    table.add_row("refined (ICP)", f"{rre:.3f}", f"{rte:.3f}")
    console.print(table)
    console.print(
        f"{'[green]registered[/]' if ok else '[red]failed[/]'} at normal precision (1.5 deg, 0.6 m); "
        f"p_correct {result.p_correct:.3f} (verdict {result.verdict}), confidence {result.confidence:.2f}, "
        f"{result.n_hypotheses} hypotheses in {result.info.get('passes', 1)} pass(es), {result.timings['total']:.1f} s "
        f"({', '.join(f'{k} {v:.2f}' for k, v in result.timings.items() if k != 'total')})",
        highlight=False,
    )
    aligned = transform_points(result.T_target_source, source[:, :3])
    write_ply(out_dir / "source_aligned.ply", aligned)
    write_ply(out_dir / "target.ply", target[:, :3])
    plot_top_down(out_dir / "aligned_top_down.png", aligned, target[:, :3],
                  f"umereg demo: yaw {yaw_deg:.0f} deg, {distance_m:.0f} m; RRE {rre:.2f} deg, RTE {rte:.2f} m")
    cfg.save(out_dir / "config.json")
    summary = {"rre_deg": float(rre), "rte_m": float(rte), "success_normal": bool(ok), **result.to_dict(),
               "T_gt": T_gt.tolist()}
    (out_dir / "result.json").write_text(json.dumps(summary, indent=2) + "\n")
    console.print(f"wrote {out_dir}/: source_aligned.ply, target.ply, aligned_top_down.png, config.json, result.json")
    return summary
