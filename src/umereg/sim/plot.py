"""Top-down rendering of a world (and optionally a trajectory) with the ray caster."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umereg.sim._shapes import CLASS_NAMES

_CLASS_COLORS = {
    "none": (1.0, 1.0, 1.0), "road": (0.35, 0.35, 0.38), "lane-marking": (0.95, 0.95, 0.95),
    "sidewalk": (0.72, 0.70, 0.66), "terrain": (0.62, 0.75, 0.45), "building": (0.80, 0.55, 0.40),
    "window": (0.45, 0.60, 0.80), "wall": (0.65, 0.45, 0.35), "fence": (0.45, 0.40, 0.55),
    "vegetation": (0.15, 0.50, 0.15), "trunk": (0.45, 0.30, 0.15), "pole": (0.10, 0.10, 0.10),
    "traffic-sign": (0.95, 0.15, 0.15), "car": (0.15, 0.30, 0.85), "car-glass": (0.30, 0.50, 0.95),
    "other-object": (0.85, 0.75, 0.10),
}


def topdown_image(world, res: float = 0.5, extent: float | None = None):
    """RGB image (H, W, 3) in [0, 1] of the world seen from above, and its extent.

    Colours encode the semantic class of the highest surface, shaded by its slope and
    brightened with height. Returns ``(image, (xmin, xmax, ymin, ymax))``.
    """
    xmin, xmax, ymin, ymax = world.bounds
    if extent is not None:
        xmin, xmax, ymin, ymax = -extent, extent, -extent, extent
    xs = np.arange(xmin + res / 2, xmax, res)
    ys = np.arange(ymin + res / 2, ymax, res)
    X, Y = np.meshgrid(xs, ys)
    top = float(world.gg[5]) + 1.0
    o = np.stack([X.ravel(), Y.ravel(), np.full(X.size, top)], 1)
    d = np.zeros_like(o)
    d[:, 2] = -1.0
    t, n, _, cls = world.cast(o, d, top + 100.0, 0)
    z = np.where(np.isfinite(t), top - t, np.nan).reshape(X.shape)
    pal = np.array([_CLASS_COLORS[c] for c in CLASS_NAMES])
    rgb = pal[cls].reshape(X.shape + (3,))
    shade = 0.55 + 0.45 * np.clip(n[:, 2].astype(float) * 0.7 + 0.3 * n[:, 0] + 0.2 * n[:, 1], 0, 1).reshape(X.shape)
    zz = np.nan_to_num(z - np.nanmin(z))
    lift = np.clip(zz / 40.0, 0, 0.35)[..., None]
    img = np.clip(rgb * shade[..., None] * (1 - lift) + lift, 0, 1)
    return img, (xmin, xmax, ymin, ymax)


def render_topdown(world, path, poses=None, *, res: float = 0.5, title: str | None = None) -> Path:
    """Save a top-down PNG of ``world`` to ``path``; ``poses`` (n, 4, 4) are drawn as a track."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img, ext = topdown_image(world, res)
    fig, ax = plt.subplots(figsize=(10, 10), dpi=110)
    ax.imshow(img, origin="lower", extent=ext, interpolation="nearest")
    if poses is not None and len(poses):
        p = np.asarray(poses)[:, :2, 3]
        ax.plot(p[:, 0], p[:, 1], "-", color="k", lw=0.6, alpha=0.6)
        sc = ax.scatter(p[:, 0], p[:, 1], c=np.arange(len(p)), cmap="plasma", s=4, zorder=3)
        step = max(len(p) // 40, 1)
        P = np.asarray(poses)[::step]
        ax.quiver(P[:, 0, 3], P[:, 1, 3], P[:, 0, 0], P[:, 1, 0], np.arange(len(P)) * step, cmap="plasma",
                  scale=45, width=0.004, zorder=4)
        ax.plot(p[0, 0], p[0, 1], "o", color="yellow", ms=9, mec="k", zorder=5, label="start")
        ax.legend(loc="upper right")
        fig.colorbar(sc, ax=ax, fraction=0.035, pad=0.01, label="frame")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"umereg.sim world {world.seed}")
    handles = [plt.Rectangle((0, 0), 1, 1, color=_CLASS_COLORS[c]) for c in CLASS_NAMES[1:]]
    fig.legend(handles, CLASS_NAMES[1:], loc="lower center", ncol=8, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
