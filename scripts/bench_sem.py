"""Runtime and quality of the SEM per real scan.

For each scan (default: the 7 real KITTI HDL-64 scans in shared/data/kitti), each method is
run ``--repeat`` times after one warm-up call (numba compilation is cached on disk, the
warm-up only loads it); the whole stage ``umereg.sem.equalize`` is timed, wall clock and
process CPU time. Quality per scan: coverage (share of raw points within 2 rho of an SEM
point, raw points within 50 m), NN-spacing CV (SEM points within 50 m) and the point count.

    .venv/bin/python scripts/bench_sem.py                      # range_image + voxel on KITTI
    .venv/bin/python scripts/bench_sem.py --methods range_image,voxel,mls --repeat 15 --json runs/bench_sem.json
    .venv/bin/python scripts/bench_sem.py --nuscenes           # the nuScenes sweep (ring field) too
    .venv/bin/python scripts/bench_sem.py --figures docs/img --repeat 0   # only the docs figures
    .venv/bin/python scripts/bench_sem.py --repeat 0 --beams --freespace --unorganised  # the other figures
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def make_figures(outdir: Path) -> None:
    """docs/img/sem_kitti_crop.png (raw / voxel grid / range-image SEM, top view of a street
    side with a parked car, poles and a wall) and docs/img/sem_gap.png (constructed box in
    front of a wall, side view: the SEM vs the same mesher with the discontinuity test off)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from umereg.config import SEMConfig
    from umereg.sem import equalize
    from umereg.sem.quality import constructed_scan

    outdir.mkdir(parents=True, exist_ok=True)
    p = np.fromfile(DATA / "kitti" / "sequences" / "00" / "velodyne" / "000000.bin", np.float32)
    p = p.reshape(-1, 4)[:, :3].astype(np.float64)
    clouds = [("raw scan (KITTI 00/000000)", p), ("plain voxel grid (no SEM)", equalize(p, SEMConfig(method="voxel"))),
              ("range-image SEM", equalize(p, SEMConfig(method="range_image")))]
    X, Y = (0.0, 30.0), (3.0, 17.0)
    fig, axes = plt.subplots(3, 1, figsize=(11, 15))
    fig.subplots_adjust(hspace=0.32, top=0.92, bottom=0.05)
    for ax, (title, q) in zip(axes, clouds):
        m = (q[:, 0] > X[0]) & (q[:, 0] < X[1]) & (q[:, 1] > Y[0]) & (q[:, 1] < Y[1]) & (q[:, 2] < 1.5)
        sc = ax.scatter(q[m, 0], q[m, 1], c=q[m, 2], s=1.5 if "raw" in title else 4, cmap="viridis", vmin=-2, vmax=1,
                        marker="s" if "raw" not in title else "o", linewidths=0)
        ax.set_aspect("equal")
        ax.set_xlim(*X)
        ax.set_ylim(*Y)
        ax.set_title(f"{title}: {m.sum()} points in the crop")
        ax.set_xlabel("x (m, sensor frame)")
        ax.set_ylabel("y (m)")
    fig.colorbar(sc, ax=axes, label="z (m)", shrink=0.6)
    fig.suptitle("Top view, rho = 0.3 m. Ground rings are filled; the shadows behind the car (x~10) and the\n"
                 "poles stay empty: nothing is invented between an object and the wall behind it (y~12).")
    fig.savefig(outdir / "sem_kitti_crop.png", dpi=90)
    plt.close(fig)

    pts, _ = constructed_scan(seed=0, wall_x=16.0)
    good = equalize(pts, SEMConfig(method="range_image"))
    loose = equalize(pts, SEMConfig(method="range_image", steep_incidence_deg=0.001, min_incidence_deg=0.0))
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    for ax, (title, q) in zip(axes, [("raw constructed scan: box x 10-12 m, wall x = 16 m", pts),
                                      ("range-image SEM", good),
                                      ("same mesher, discontinuity test off (edges kept at any incidence)", loose)]):
        m = (np.abs(q[:, 1]) < 0.45) & (q[:, 0] > 4) & (q[:, 0] < 17)
        ax.scatter(q[m, 0], q[m, 2], s=6, c="k" if "raw" in title else "tab:blue", marker="s", linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(f"{title} (slice |y| < 0.45 m)")
        ax.set_ylabel("z (m)")
        ax.axvspan(12.3, 15.7, color="tab:red", alpha=0.08)
    axes[-1].set_xlabel("x (m): the red band is the free space between box and wall")
    fig.tight_layout()
    fig.savefig(outdir / "sem_gap.png", dpi=90)
    plt.close(fig)
    print(f"wrote {outdir / 'sem_kitti_crop.png'} and {outdir / 'sem_gap.png'}")


def _kitti_scan(name: str) -> np.ndarray:
    p = DATA / "kitti" / "sequences" / "00" / "velodyne" / f"{name}.bin"
    return np.fromfile(p, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


def _kitti_T(src: str, tgt: str) -> np.ndarray:
    for line in (DATA / "kitti" / "pairs.txt").read_text().splitlines():
        a = line.split()
        if not line.startswith("#") and a[1] == src and a[2] == tgt:
            T = np.eye(4)
            T[:3, :] = np.array(a[5:17], dtype=np.float64).reshape(3, 4)
            return T
    raise KeyError((src, tgt))


def beam_figures() -> None:
    """Beam recovery: constructed scan (file order / shuffled / with a 0.21 m laser offset),
    real KITTI scans shuffled (purity against the file-order beams), nuScenes ring vs
    elevation clustering."""
    from umereg.sem.beams import beams_from_elevation, beams_from_order, beams_from_ring
    from umereg.sem.quality import constructed_scan

    def purity(true, pred):
        m = (pred >= 0) & (true >= 0)
        M = np.zeros((true.max() + 1, pred.max() + 1), np.int64)
        np.add.at(M, (true[m], pred[m]), 1)
        return M.max(axis=1).sum() / m.sum(), float(np.mean(pred < 0))

    pts, ring = constructed_scan(seed=0)
    perm = np.random.default_rng(0).permutation(len(pts))
    o = beams_from_order(pts)
    e = beams_from_elevation(pts[perm])
    e2 = beams_from_elevation(pts[perm] + np.array([0.0, 0.0, 0.21]))
    print(f"constructed 64-beam scan: file order {o.n_beams} beams, {np.mean(o.beam == ring):.4f} exact; "
          f"shuffled -> elevation {e.n_beams} beams, {np.mean(e.beam == ring[perm]):.4f} exact; "
          f"shuffled + 0.21 m laser offset {e2.n_beams} beams, purity {purity(ring[perm], e2.beam)[0]:.4f}")
    for name in ("000000", "000005", "000015"):
        p = _kitti_scan(name)
        o = beams_from_order(p)
        perm = np.random.default_rng(0).permutation(len(p))
        e = beams_from_elevation(p[perm])
        if e is None:
            print(f"KITTI {name}: order {o.n_beams} beams; shuffled: no beams found")
            continue
        eb = np.empty_like(e.beam)
        eb[perm] = e.beam
        pur, un = purity(o.beam, eb)
        print(f"KITTI {name}: file order {o.n_beams} beams; shuffled -> elevation {e.n_beams} beams, "
              f"purity {pur:.3f} (share of points in the majority recovered beam of their file-order beam), "
              f"unassigned {un:.3f}")
    raw = np.fromfile(DATA / "nuscenes" / "LIDAR_TOP_sample.pcd.bin", np.float32).reshape(-1, 5)
    p = raw[:, :3].astype(np.float64)
    r = beams_from_ring(p, raw[:, 4])
    e = beams_from_elevation(p)
    pur, un = purity(r.beam, e.beam) if e is not None else (float("nan"), float("nan"))
    print(f"nuScenes: ring field {r.n_beams} beams; elevation clustering "
          f"{None if e is None else e.n_beams} beams, purity {pur:.3f}, unassigned {un:.3f}")


def freespace_figures() -> None:
    """Invented surface, measured with the rays of another scan of the same place: of the
    voxels the SEM adds to the plain voxel grid (within 20 m of the other sensor), the share
    that a ray of the other scan passes within 0.1 m of and ends > 2 m beyond; next to the
    same share for the raw voxel grid itself (the floor from voxel snapping, silhouettes,
    moving objects) and for the mesher with its discontinuity test switched off."""
    from umereg.config import SEMConfig
    from umereg.geometry import transform_points
    from umereg.sem import equalize
    from umereg.sem.quality import free_space_violations

    def rates(sem, vox, rays, origin):
        known = set(map(tuple, np.floor(vox / 0.3).astype(np.int64)))
        sel = sem[np.linalg.norm(sem - origin, axis=1) < 20.0]
        added = np.array([tuple(k) not in known for k in np.floor(sel / 0.3).astype(np.int64)])
        fa = free_space_violations(sel[added], rays, origin, radius=0.1, margin=2.0) if added.any() else 0.0
        return int(added.sum()), fa

    cases = []
    for src, tgt in (("000005", "000000"), ("000015", "000005"), ("000015", "000000")):
        T = _kitti_T(src, tgt)
        cases.append((f"KITTI {src}->{tgt}", _kitti_scan(tgt), transform_points(T, _kitti_scan(src)), T[:3, 3]))
    try:
        from umereg.sim import simulate_pair

        s, t, T = simulate_pair(world_seed=0, sensor="hdl64", distance_m=5.0, yaw_deg=0.0, seed=0)
        cases.append(("sim w0 d5", t[:, :3].astype(np.float64), transform_points(T, s[:, :3].astype(np.float64)), T[:3, 3]))
    except ImportError:
        pass
    loose = SEMConfig(method="range_image", steep_incidence_deg=0.001, min_incidence_deg=0.0)
    for name, A, rays, o in cases:
        vox = equalize(A, SEMConfig(method="voxel"))
        sel = vox[np.linalg.norm(vox - o, axis=1) < 20.0]
        floor = free_space_violations(sel, rays, o, radius=0.1, margin=2.0)
        n_good, good = rates(equalize(A, SEMConfig(method="range_image")), vox, rays, o)
        n_bad, bad = rates(equalize(A, loose), vox, rays, o)
        print(f"{name}: raw voxel grid {floor:.3f}; SEM-added voxels {good:.3f} (of {n_good}); "
              f"discontinuity test off: added {bad:.3f} (of {n_bad})")


def unorganised_figures() -> None:
    """voxel / mls / poisson on the 3DMatch fragments (rho 2.5 cm) and the bunny (3 mm)."""
    from umereg.config import SEMConfig
    from umereg.io import read_points
    from umereg.sem import equalize, resolve_method
    from umereg.sem.quality import coverage, spacing_cv

    files = [(p, 0.025) for p in sorted((DATA / "3dmatch").glob("*.ply"))] + \
            [(p, 0.003) for p in sorted((DATA / "bunny").glob("*.ply"))]
    for path, rho in files:
        p = read_points(path)
        p = p[np.isfinite(p).all(axis=1)]
        auto = resolve_method(p, SEMConfig(voxel_size=rho))[0]
        line = [f"{path.parent.name}/{path.name} ({len(p)} pts, rho {rho}, auto -> {auto}):"]
        for m in ("voxel", "mls", "poisson"):
            cfg = SEMConfig(method=m, voxel_size=rho, trim_rho=3.0)
            equalize(p, cfg)
            t0 = time.perf_counter()
            sem = equalize(p, cfg)
            dt = time.perf_counter() - t0
            line.append(f"{m} {len(sem)} pts cov {coverage(p, sem, rho):.3f} cv {spacing_cv(sem):.3f} "
                        f"cv(k=6) {spacing_cv(sem, k=6):.3f} {dt * 1e3:.0f} ms;")
        print(" ".join(line), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--methods", default="range_image,voxel")
    ap.add_argument("--repeat", type=int, default=11)
    ap.add_argument("--threads", type=int, default=1, help="numba threads (set before import)")
    ap.add_argument("--nuscenes", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--figures", type=Path, default=None, help="write the docs figures into this folder")
    ap.add_argument("--beams", action="store_true", help="beam-recovery figures")
    ap.add_argument("--freespace", action="store_true", help="invented-surface figures (cross-scan free space)")
    ap.add_argument("--unorganised", action="store_true", help="mls / poisson on 3DMatch and the bunny")
    args = ap.parse_args()
    os.environ.setdefault("NUMBA_NUM_THREADS", str(args.threads))
    if args.figures is not None:
        make_figures(args.figures)
    if args.beams:
        beam_figures()
    if args.freespace:
        freespace_figures()
    if args.unorganised:
        unorganised_figures()
    if args.repeat == 0:
        return

    from umereg.config import SEMConfig
    from umereg.sem import equalize
    from umereg.sem.quality import coverage, spacing_cv

    scans = []
    for p in sorted((DATA / "kitti" / "sequences" / "00" / "velodyne").glob("*.bin")):
        scans.append((f"kitti/{p.stem}", np.fromfile(p, np.float32).reshape(-1, 4)[:, :3].astype(np.float64), None))
    if args.nuscenes:
        raw = np.fromfile(DATA / "nuscenes" / "LIDAR_TOP_sample.pcd.bin", np.float32).reshape(-1, 5)
        scans.append(("nuscenes", raw[:, :3].astype(np.float64), raw[:, 4]))
    if not scans:
        raise SystemExit(f"no scans under {DATA}")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    out = {"load_average_1min_at_start": load, "cpu_count": os.cpu_count(), "repeat": args.repeat, "rows": []}
    print(f"load average {load:.2f} on {os.cpu_count()} cores; {args.repeat} timed runs per scan and method")
    print(f"{'scan':16s} {'method':12s} {'points':>7s} {'out':>7s} {'wall med ms':>11s} {'wall min':>8s} "
          f"{'cpu med ms':>10s} {'cov50':>6s} {'cv50':>6s}")
    for m in args.methods.split(","):
        cfg = SEMConfig(method=m)
        for name, pts, ring in scans:
            sem = equalize(pts, cfg, ring=ring)  # warm-up
            wall, cpu = [], []
            for _ in range(args.repeat):
                t0, c0 = time.perf_counter(), time.process_time()
                sem = equalize(pts, cfg, ring=ring)
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
            row = {
                "scan": name, "method": m, "points": len(pts), "out": len(sem),
                "wall_median_ms": 1e3 * statistics.median(wall), "wall_min_ms": 1e3 * min(wall),
                "cpu_median_ms": 1e3 * statistics.median(cpu),
                "coverage_50m": coverage(pts, sem, cfg.voxel_size, max_range=50.0),
                "spacing_cv_50m": spacing_cv(sem, max_range=50.0),
            }
            out["rows"].append(row)
            print(f"{name:16s} {m:12s} {row['points']:7d} {row['out']:7d} {row['wall_median_ms']:11.1f} "
                  f"{row['wall_min_ms']:8.1f} {row['cpu_median_ms']:10.1f} {row['coverage_50m']:6.3f} "
                  f"{row['spacing_cv_50m']:6.3f}", flush=True)
    for m in args.methods.split(","):
        rows = [r for r in out["rows"] if r["method"] == m and r["scan"].startswith("kitti")]
        if rows:
            med = statistics.median(r["wall_median_ms"] for r in rows)
            print(f"KITTI {m}: median over scans of the per-scan median wall time {med:.1f} ms "
                  f"(CPU {statistics.median(r['cpu_median_ms'] for r in rows):.1f} ms)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
