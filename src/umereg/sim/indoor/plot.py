"""Top view of a scene's fragments (matplotlib, imported lazily)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_fragments_topview(sf, path=None, *, max_points: int = 3000, dpi: int = 90, title: str | None = None):
    """Plot the fragments of a :class:`~umereg.sim.indoor.pairs.SceneFragments` from above:
    points between 5 cm above the floor and 10 cm below the ceiling (walls and furniture),
    coloured by fragment index, at most ``max_points`` per fragment, over the room outlines,
    with the camera path in black. Saves to ``path`` (PNG) when given; returns the figure."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    scene = sf.scene
    fig, ax = plt.subplots(figsize=(6.4, 5.2), dpi=dpi)
    for r in scene.rooms:
        ax.add_patch(plt.Rectangle((r[0], r[2]), r[1] - r[0], r[3] - r[2], fill=False, lw=0.8, ec="0.55"))
    n = len(sf.fragments)
    cmap = plt.get_cmap("turbo")
    for f in sf.fragments:
        w = f.world_points()
        w = w[(w[:, 2] > 0.05) & (w[:, 2] < scene.height - 0.1)]
        if len(w) > max_points:
            w = w[:: int(np.ceil(len(w) / max_points))]
        ax.scatter(w[:, 0], w[:, 1], s=1.0, color=cmap(f.index / max(n - 1, 1)), linewidths=0, rasterized=True)
    p = sf.poses[:, :3, 3]
    ax.plot(p[:, 0], p[:, 1], "k-", lw=0.7)
    ax.plot(p[0, 0], p[0, 1], "ko", ms=3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, max(n - 1, 1)))
    fig.colorbar(sm, ax=ax, label="fragment index", shrink=0.8)
    ax.set_title(title or f"scene {scene.seed}: {n} fragments, {scene.n_rooms} room(s)", fontsize=9)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    return fig
