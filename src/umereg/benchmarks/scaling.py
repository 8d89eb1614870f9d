"""Scaling benchmark: seconds and peak memory of the input preparation vs the number of points.

Maps, not scans: dense overlapping LiDAR sweeps merged in a world frame, shuffled (no scan
order left) and moved by a UTM-size offset, so ``sem.method=auto`` takes the unorganised
(MLS) path, as it does for a real map.

* ``kitti_map`` — real KITTI scans merged with their poses (six scans of sequence 00 are
  ~750 k points).
* ``sim_map`` — any size: simulated HDL-64 sweeps about 1 m apart along a trajectory of one
  simulator world (~100 k points each; 10 M points = ~100 sweeps over ~100 m of road),
  cached as one float32 world-frame file.
* ``run_scaling`` — for each size, one fresh subprocess (so that its peak RSS is its own):
  write the map as ``.npy`` (float64), then time ``io`` (``umereg.inputs.as_points`` of the
  file), the pipeline's raw-cloud check, and the SEM, wall and CPU (``time.process_time``),
  with the load average; results to JSON, ``plot_scaling`` draws seconds vs points.
* ``time_scan_to_map`` — a KITTI scan registered against the six-scan map, per stage.

``umereg bench-scaling`` (``umereg.cli.scaling_cmd``) is the command line. Nothing in the stages imports this.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

UTM_OFFSET = (500_000.0, 4_000_000.0, 100.0)
DEFAULT_SIZES = (30_000, 100_000, 300_000, 1_000_000, 2_000_000, 5_000_000, 10_000_000)


# --------------------------------------------------------------------------- maps


def kitti_map(root: str | Path, sequence: str = "00", frames: Sequence[int] = range(6),
              offset: Sequence[float] = UTM_OFFSET, seed: int = 0) -> np.ndarray:
    """KITTI scans ``frames`` of ``sequence`` merged into the world frame of the poses
    (``umereg.datasets.kitti``: velodyne poses from the camera-0 poses and ``calib.txt``),
    shuffled, plus ``offset``: (N, 3) float64."""
    from umereg.datasets.kitti import KittiOdometry

    ds = KittiOdometry(root)
    P = ds.poses(sequence)
    parts = []
    for f in frames:
        s = np.fromfile(ds.scan_path(sequence, f), np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        parts.append(s @ P[f][:3, :3].T + P[f][:3, 3])
    m = np.concatenate(parts)
    m = m[np.random.default_rng(seed).permutation(len(m))]
    m += np.asarray(offset, dtype=np.float64)
    return m


def _sim_sweeps(n_frames: int, world_seed: int, traj_seed: int, sensor: str,
                cache_dir: Path | None) -> tuple[np.ndarray, np.ndarray]:
    """World-frame float32 points of ``n_frames`` consecutive sweeps and the per-sweep counts."""
    path = None
    if cache_dir is not None:
        cache_dir = Path(cache_dir)
        for p in sorted(cache_dir.glob(f"sim_w{world_seed}_t{traj_seed}_{sensor}_*f.npz")):
            if int(p.stem.split("_")[-1][:-1]) >= n_frames:
                with np.load(p) as z:
                    counts = z["counts"][:n_frames]
                    return z["points"][: int(counts.sum())], counts
        path = cache_dir / f"sim_w{world_seed}_t{traj_seed}_{sensor}_{n_frames}f.npz"
    from umereg import sim

    world = sim.generate_world(world_seed)
    poses = sim.generate_trajectory(world, n_frames, seed=traj_seed)
    rng = np.random.default_rng([world_seed, traj_seed])
    parts, counts = [], []
    for T in poses:
        s = sim.scan(world, T, sensor, rng)[:, :3].astype(np.float64)
        parts.append((s @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
        counts.append(len(s))
    pts, counts = np.concatenate(parts), np.asarray(counts, dtype=np.int64)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, points=pts, counts=counts)
    return pts, counts


def sim_map(n_points: int, *, world_seed: int = 7, traj_seed: int = 0, sensor: str = "hdl64",
            offset: Sequence[float] = UTM_OFFSET, seed: int = 0, cache_dir: str | Path | None = None,
            points_per_sweep: int = 100_000) -> np.ndarray:
    """A simulated map of exactly ``n_points`` points: the fewest consecutive sweeps (about
    1 m apart) holding that many, merged, shuffled, cut to ``n_points``, plus ``offset``."""
    n_frames = max(1, int(np.ceil(n_points / (0.9 * points_per_sweep))))
    while True:
        pts, counts = _sim_sweeps(n_frames, world_seed, traj_seed, sensor,
                                  Path(cache_dir) if cache_dir is not None else None)
        if len(pts) >= n_points:
            break
        n_frames = int(np.ceil(n_frames * 1.2)) + 1
    k = int(np.searchsorted(np.cumsum(counts), n_points)) + 1  # sweeps needed
    sub = pts[: int(counts[:k].sum())]
    idx = np.random.default_rng(seed).permutation(len(sub))[:n_points]
    m = sub[idx].astype(np.float64)
    m += np.asarray(offset, dtype=np.float64)
    return m


# --------------------------------------------------------------------------- one measurement


def _peak_rss_mb() -> float:
    """Peak RSS of this process image: VmHWM (reset by exec). ``ru_maxrss`` is not used where
    VmHWM exists: Linux carries it over from the parent across fork + exec, so a child of a
    large process would report the parent's size."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:  # pragma: no cover - not Linux
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # pragma: no cover


def _reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0: ``5`` to /proc/self/clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:  # pragma: no cover - not Linux / not allowed
        return False


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:  # pragma: no cover - not Linux
        return float("nan")


def measure_prep(path: str | Path, preset: str = "outdoor", repeat: int = 1, sem_overrides: dict | None = None
                 ) -> dict[str, Any]:
    """Time the preparation of one cloud file: ``io`` (as_points), ``check`` (the pipeline's
    raw-cloud geometry check) and ``sem`` (``umereg.sem.equalize``), best of ``repeat`` by
    wall time after a warm-up on a small cloud. Returns a dict (seconds, counts, MB)."""
    from umereg.config import preset as get_preset
    from umereg.inputs import as_points
    from umereg.pipeline import check_geometry
    from umereg.sem import equalize, resolve_method

    cfg = get_preset(preset).sem
    if sem_overrides:
        cfg = cfg.model_copy(update=sem_overrides)
    # warm-up: numba kernels from their cache (or compiled) outside the timed region
    from umereg.sem.surface import mls_equalize

    warm = np.load(str(path), mmap_mode="r")[:60_000].copy()
    equalize(warm[:20_000], cfg)
    mls_equalize(warm, cfg, tile_points=20_000)  # the slab path too
    del warm
    rss_before = _rss_mb()
    best: dict[str, Any] | None = None
    for _ in range(max(1, repeat)):
        rec: dict[str, Any] = {}
        t0, c0 = time.perf_counter(), time.process_time()
        pts = as_points(str(path))
        t1, c1 = time.perf_counter(), time.process_time()
        check_geometry(pts, "target", cfg.voxel_size)
        io_peak = _peak_rss_mb()
        rss_sem0 = _rss_mb()
        reset = _reset_peak_rss()
        t2, c2 = time.perf_counter(), time.process_time()
        sem = equalize(pts, cfg)
        t3, c3 = time.perf_counter(), time.process_time()
        rec["sem_extra_mb"] = _peak_rss_mb() - rss_sem0 if reset else float("nan")
        rec["io_peak_mb"] = io_peak
        rec.update(io_wall=t1 - t0, io_cpu=c1 - c0, check_wall=t2 - t1, check_cpu=c2 - c1,
                   sem_wall=t3 - t2, sem_cpu=c3 - c2, prep_wall=t3 - t0, prep_cpu=c3 - c0,
                   n_points=len(pts), n_sem=len(sem))
        if best is None or rec["prep_wall"] < best["prep_wall"]:
            best = rec
        del pts, sem
    assert best is not None
    peak = max(_peak_rss_mb(), max(best.get("io_peak_mb", 0.0), 0.0))
    best["method"] = resolve_method(as_points(str(path)), cfg)[0]  # untimed, after the peak was read
    best.update(rss_before_mb=rss_before, peak_rss_mb=peak, loadavg=os.getloadavg(),
                numba_threads=_numba_threads(), repeat=repeat)
    return best


def _numba_threads() -> int:
    import numba

    return int(numba.get_num_threads())


# --------------------------------------------------------------------------- the sweep


def run_scaling(sizes: Sequence[int] = DEFAULT_SIZES, *, out_json: str | Path | None = None,
                work_dir: str | Path = ".cache/scaling", kitti_root: str | Path | None = None,
                preset: str = "outdoor", repeat: int = 3, timeout_s: float = 1800.0,
                omp_wait_policy: str | None = None, log=print) -> dict[str, Any]:
    """For each size (and the real KITTI map when ``kitti_root`` holds sequence 00), write
    the map to ``work_dir`` and measure it in a fresh subprocess (``measure_prep``). Sizes
    above 2 M points are measured once. ``omp_wait_policy`` (e.g. ``"passive"``) is set as
    ``OMP_WAIT_POLICY`` for the subprocesses: OpenMP's default spinning at barriers burns CPU
    on a loaded machine (docs/timings.md). Returns (and writes to ``out_json``) the records."""
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    cases: list[tuple[str, int, Path]] = []
    for n in sizes:
        path = work_dir / f"sim_map_{n}.npy"
        if not path.exists():
            log(f"building sim map of {n} points ...")
            np.save(path, sim_map(int(n), cache_dir=work_dir))
        cases.append(("sim", int(n), path))
    if kitti_root is not None and (Path(kitti_root) / "sequences" / "00").is_dir():
        path = work_dir / "kitti_map6.npy"
        if not path.exists():
            np.save(path, kitti_map(kitti_root))
        cases.append(("kitti6", int(np.load(path, mmap_mode="r").shape[0]), path))
    records = []
    for kind, n, path in sorted(cases, key=lambda c: c[1]):
        reps = repeat if n <= 2_000_000 else 1
        cmd = [sys.executable, "-m", "umereg.benchmarks.scaling", "--one", str(path),
               "--preset", preset, "--repeat", str(reps)]
        log(f"{kind} {n}: {' '.join(cmd[1:])}")
        env = dict(os.environ)
        if omp_wait_policy:
            env["OMP_WAIT_POLICY"] = omp_wait_policy.upper()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
        if proc.returncode != 0:
            rec = {"error": proc.stderr[-2000:], "returncode": proc.returncode}
        else:
            rec = json.loads(proc.stdout.strip().splitlines()[-1])
        rec.update(kind=kind, size=n, file=str(path))
        log(json.dumps(rec))
        records.append(rec)
    result = {"preset": preset, "cpu_count": os.cpu_count(), "records": records,
              "omp_wait_policy": (omp_wait_policy or os.environ.get("OMP_WAIT_POLICY") or "default"),
              "python": sys.version.split()[0], "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    if out_json is not None:
        Path(out_json).parent.mkdir(parents=True, exist_ok=True)
        Path(out_json).write_text(json.dumps(result, indent=1))
    return result


def time_scan_to_map(kitti_root: str | Path, frame: int = 15, runs: int = 3, preset: str = "outdoor",
                     log=print) -> list[dict[str, Any]]:
    """``umereg.register(scan, map)`` of KITTI 00 ``frame`` (sensor frame) against the
    six-scan KITTI map (``kitti_map``), ``runs`` times in this process (the first one warms
    up): per run wall / CPU per stage, RRE / RTE against the poses, confidence."""
    import umereg
    from umereg.datasets.kitti import KittiOdometry
    ds = KittiOdometry(kitti_root)
    m = kitti_map(kitti_root)
    scan = np.fromfile(ds.scan_path("00", frame), np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    T_gt = ds.poses("00")[frame].copy()
    T_gt[:3, 3] += np.asarray(UTM_OFFSET)
    out = []
    for run in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        r = umereg.register(scan, m, preset=preset)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        E = np.linalg.inv(T_gt) @ r.T_target_source
        rre = float(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))
        rec = {"run": run, "wall": wall, "cpu": cpu, "rre_deg": rre, "rte_m": float(np.linalg.norm(E[:3, 3])),
               "confidence": float(r.confidence), "timings": dict(r.timings), "cpu_times": dict(r.info.get("cpu_times", {})),
               "n_raw": r.info.get("n_raw"), "n_sem": r.info.get("n_sem"), "loadavg": os.getloadavg()}
        log(json.dumps(rec))
        out.append(rec)
    return out


def plot_scaling(result: dict[str, Any], out_png: str | Path) -> Path:
    """Log-log seconds (wall and CPU, SEM and io-to-SEM) and peak RSS vs points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [r for r in result["records"] if "error" not in r]
    sim = sorted((r for r in recs if r["kind"] == "sim"), key=lambda r: r["n_points"])
    real = [r for r in recs if r["kind"] != "sim"]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.3))
    n = np.array([r["n_points"] for r in sim], dtype=float)
    for key, style, label in (("prep_wall", "o-", "io→SEM, wall"), ("prep_cpu", "o--", "io→SEM, CPU"),
                              ("sem_wall", "s-", "SEM, wall"), ("sem_cpu", "s--", "SEM, CPU")):
        ax.loglog(n, [r[key] for r in sim], style, label=label, ms=4)
    for r in real:
        ax.loglog([r["n_points"]], [r["prep_wall"]], "k*", ms=10)
        ax.loglog([r["n_points"]], [r["sem_cpu"]], "kx", ms=8)
    if real:
        ax.plot([], [], "k*", label="KITTI 6-scan map, io→SEM wall")
        ax.plot([], [], "kx", label="KITTI 6-scan map, SEM CPU")
    if len(n):
        ref = sim[-1]["prep_cpu"] * n / n[-1]
        ax.loglog(n, ref, ":", color="grey", label="linear (through the last CPU point)")
    ax.axhline(1.5, color="r", lw=0.8, ls=":")
    ax.axvline(1e6, color="r", lw=0.8, ls=":")
    ax.set_xlabel("points in the map")
    ax.set_ylabel("seconds")
    ax.set_title("outdoor preset, unorganised maps (sem auto → mls)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax2.loglog(n, [r["peak_rss_mb"] - r["rss_before_mb"] for r in sim], "o-",
               label="io → SEM: peak RSS − RSS before")
    if all(np.isfinite(r.get("sem_extra_mb", np.nan)) for r in sim):
        ax2.loglog(n, [max(r["sem_extra_mb"], 0.1) for r in sim], "s-",
                   label="SEM alone: its peak − RSS before it")
    ax2.loglog(n, n * 24 / 2**20, ":", color="grey", label="the input itself (N×3 float64)")
    ax2.set_xlabel("points in the map")
    ax2.set_ylabel("MB")
    ax2.set_title("memory on top of the warm process (imports, kernels)")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=7)
    la = [r["loadavg"][0] for r in recs]
    fig.suptitle(f"{result.get('cpu_count')} CPU cores shared; load average {min(la):.1f}–{max(la):.1f} during the runs; "
                 f"OMP_WAIT_POLICY {result.get('omp_wait_policy', 'default')}",
                 fontsize=9)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def _main(argv: Sequence[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m umereg.benchmarks.scaling")
    ap.add_argument("--one", help="measure one map file (.npy) and print one JSON line")
    ap.add_argument("--preset", default="outdoor")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(measure_prep(args.one, args.preset, args.repeat)))
        return 0
    ap.error("use umereg bench-scaling for the sweep")
    return 2


if __name__ == "__main__":
    raise SystemExit(_main())
