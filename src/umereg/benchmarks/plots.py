"""Run plots: the CRE CDF (the paper's joint plot) and an RRE / RTE scatter (PNG)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from umereg.metrics import KITTI_5DEG_2M, NORMAL_PRECISION, STRICT_PRECISION


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _finite(a: Sequence[float | None]) -> np.ndarray:
    x = np.array([np.nan if v is None else float(v) for v in a], dtype=np.float64)
    return x


def _finish(plt, fig, ax, path, title, *, legend_loc: str, legend_size: int) -> Path:
    """Grid, legend, title, save as PNG and close."""
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc=legend_loc, fontsize=legend_size)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_cre_cdf(runs: Mapping[str, Sequence[float | None]], path: str | Path, title: str | None = None) -> Path:
    """CDF of the cube reprojection error (unit cube) per run; a missing value counts as a failure."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    lo, hi = 1e-3, 10.0
    for label, values in runs.items():
        x = _finite(values)
        n = len(x)
        if n == 0:
            continue
        xs = np.sort(np.where(np.isfinite(x), x, np.inf))
        xs = np.clip(xs, lo, None)
        ys = np.arange(1, n + 1) / n
        ax.step(np.concatenate([[lo], xs]), np.concatenate([[0.0], ys]), where="post", label=f"{label} (n={n})")
    ax.set_xscale("log")
    ax.set_xlim(lo, hi)
    ax.set_ylim(0, 1.0)
    ax.set_xlabel("cube reprojection error CRE (m, unit cube)")
    ax.set_ylabel("share of pairs with CRE <= x")
    return _finish(plt, fig, ax, path, title, legend_loc="upper left", legend_size=8)


def plot_error_scatter(
    rre: Sequence[float | None], rte: Sequence[float | None], path: str | Path, title: str | None = None
) -> Path:
    """RRE vs RTE per pair (log axes) with the normal, strict and (5 deg, 2 m) boxes."""
    plt = _plt()
    x = np.clip(_finite(rre), 1e-3, 180.0)
    y = np.clip(_finite(rte), 1e-3, 1e3)
    fig, ax = plt.subplots(figsize=(5.5, 4.5), dpi=120)
    ok = np.isfinite(x) & np.isfinite(y)
    good = ok & (x <= NORMAL_PRECISION[0]) & (y <= NORMAL_PRECISION[1])
    ax.scatter(x[good], y[good], s=8, c="tab:green", label=f"recalled (normal) {good.sum()}")
    ax.scatter(x[ok & ~good], y[ok & ~good], s=8, c="tab:red", label=f"not recalled {(ok & ~good).sum()}")
    for (th_r, th_t), style, name in ((NORMAL_PRECISION, "-", "normal"), (STRICT_PRECISION, ":", "strict"),
                                      (KITTI_5DEG_2M, "--", "5°, 2 m")):
        ax.plot([1e-3, th_r, th_r], [th_t, th_t, 1e-3], style, color="k", lw=0.8, label=name)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(1e-3, 200)
    ax.set_ylim(1e-3, 1e3)
    ax.set_xlabel("RRE (deg)")
    ax.set_ylabel("RTE (m)")
    return _finish(plt, fig, ax, path, title, legend_loc="lower right", legend_size=7)
