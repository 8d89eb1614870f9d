"""RTUME error versus point noise (docs/rtume.md).

    .venv/bin/python scripts/rtume_noise_curve.py

For each noise level: 200 random neighbourhoods (600 points in a 10 m cube, oracle
features), a random rigid motion, Gaussian noise on the moved points; RTUME from the two
descriptors. Prints a markdown table and writes docs/img/rtume_noise.png.
"""

import numpy as np

from umereg.coloring.oracle import OracleColoring
from umereg.estimation import rtume
from umereg.geometry import make_T, random_rotation, transform_points
from umereg.metrics import rre_deg, rte
from umereg.ume.descriptors import ume_from_neighbourhoods

SIGMAS = [0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5]


def trial(rng, sigma, n=600):
    p = rng.uniform(-5, 5, size=(n, 3))
    f = OracleColoring(np.eye(4), seed=int(rng.integers(1 << 30)))(p).astype(np.float64)
    R, t = random_rotation(rng), rng.normal(size=3) * 10
    q = transform_points(make_T(R, t), p) + rng.normal(scale=sigma, size=p.shape)
    idx, cnt, z = np.arange(n)[None], np.array([n]), np.zeros((1, 3))
    R_hat, t_hat = rtume(ume_from_neighbourhoods(p, f, z, idx, cnt), ume_from_neighbourhoods(q, f, z, idx, cnt))
    return rre_deg(R_hat[0], R), rte(t_hat[0], t)


def main():
    rng = np.random.default_rng(0)
    rows = []
    for s in SIGMAS:
        e = np.array([trial(rng, s) for _ in range(200)])
        rows.append((s, np.median(e[:, 0]), np.percentile(e[:, 0], 90), np.median(e[:, 1]), np.percentile(e[:, 1], 90)))
    print("| noise sigma (m) | median RRE (deg) | p90 RRE (deg) | median RTE (m) | p90 RTE (m) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]:g} | {r[1]:.3g} | {r[2]:.3g} | {r[3]:.3g} | {r[4]:.3g} |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5), dpi=110)
    xs = [max(r[0], 1e-3) for r in rows]
    ax[0].loglog(xs, [max(r[1], 1e-9) for r in rows], "o-", label="median")
    ax[0].loglog(xs, [max(r[2], 1e-9) for r in rows], "s--", label="90th pct")
    ax[0].set_xlabel("point noise sigma (m; 0 plotted at 1e-3)")
    ax[0].set_ylabel("RRE (deg)")
    ax[1].loglog(xs, [max(r[3], 1e-12) for r in rows], "o-", label="median")
    ax[1].loglog(xs, [max(r[4], 1e-12) for r in rows], "s--", label="90th pct")
    ax[1].set_xlabel("point noise sigma (m)")
    ax[1].set_ylabel("RTE (m)")
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
        a.legend()
    fig.suptitle("RTUME on one 10 m neighbourhood (600 points, oracle coloring)")
    fig.tight_layout()
    fig.savefig("docs/img/rtume_noise.png")


if __name__ == "__main__":
    main()
