"""Benchmark the pure-PyTorch sparse conv backend and the coloring networks.

Builds LiDAR-like scans (ground plane + boxes over 100 m x 100 m, density falling with
range, voxelised at 0.3 m to ~30k voxels) and reports, per architecture, algorithm and
precision: forward (eval, no grad) and forward+backward (train mode) time per scan,
kernel-map construction time, parameter counts, and the bf16 vs fp32 deviation of the
final L2-normalised features (after calibrating BatchNorm statistics on a few scans).

    .venv/bin/python scripts/bench_sparse_conv.py --threads 2 --json runs/bench_sparse_conv.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pathlib
import statistics
import sys
import time

import numpy as np
import torch

from umereg.nn import CoordinateManager, build_network, count_parameters, voxelize


def lidar_like_points(
    rng: np.random.Generator,
    beams: int = 64,
    azimuth_steps: int = 1800,
    half: float = 50.0,
    n_boxes: int = 45,
    max_range: float = 80.0,
) -> np.ndarray:
    """Ray-cast a spinning LiDAR (sensor 1.8 m above the ground at the origin, elevations
    -24.8..+2 deg) against an undulating ground plane and random boxes (buildings, cars),
    cropped to the 100 m x 100 m square ``|x|, |y| < half``."""
    cx = rng.uniform(-half, half, n_boxes)
    cy = rng.uniform(-half, half, n_boxes)
    big = rng.uniform(0, 1, n_boxes) < 0.25
    sx = np.where(big, rng.uniform(5, 15, n_boxes), rng.uniform(1.6, 4.5, n_boxes))
    sy = np.where(big, rng.uniform(5, 15, n_boxes), rng.uniform(1.6, 2.2, n_boxes))
    h = np.where(big, rng.uniform(3, 10, n_boxes), rng.uniform(1.4, 2.0, n_boxes))
    keep = (np.abs(cx) > sx / 2 + 2) | (np.abs(cy) > sy / 2 + 2)  # not on the sensor
    cx, cy, sx, sy, h = cx[keep], cy[keep], sx[keep], sy[keep], h[keep]
    el = np.deg2rad(np.linspace(-24.8, 2.0, beams))
    az = np.linspace(0, 2 * np.pi, azimuth_steps, endpoint=False)
    el, az = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    d += rng.normal(0, 1e-4, d.shape)
    o = np.array([0.0, 0.0, 1.8])
    t = np.full(len(d), np.inf)
    down = d[:, 2] < -1e-6
    t[down] = -o[2] / d[down, 2]  # flat ground (undulation added to z below)
    # slab test against each box [cx-sx/2, cx+sx/2] x [..] x [0, h]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        for i in range(len(cx)):
            lo = np.array([cx[i] - sx[i] / 2, cy[i] - sy[i] / 2, 0.0])
            hi = np.array([cx[i] + sx[i] / 2, cy[i] + sy[i] / 2, h[i]])
            t1 = (lo - o) * inv
            t2 = (hi - o) * inv
            tn = np.nanmax(np.minimum(t1, t2), 1)
            tf = np.nanmin(np.maximum(t1, t2), 1)
            hit = (tf >= tn) & (tn > 0)
            t = np.where(hit & (tn < t), tn, t)
    ok = np.isfinite(t) & (t < max_range)
    p = o + d[ok] * t[ok, None]
    p += rng.normal(0, 0.02, p.shape)  # range noise
    ground = p[:, 2] < 0.05
    p[ground, 2] += 0.15 * np.sin(p[ground, 0] / 7.0) + 0.1 * np.cos(p[ground, 1] / 5.0)
    return p[(np.abs(p[:, 0]) < half) & (np.abs(p[:, 1]) < half)]


def make_scan(target: int = 30000, seed: int = 0, voxel: float = 0.3) -> np.ndarray:
    """Voxel coordinates (V, 3) int32 of a LiDAR-like scan with V ~ target (+-5%): the
    number of beams (2048 azimuth steps) is rescaled until the voxel count matches."""
    beams = 128
    coords = None
    for _ in range(4):
        pts = lidar_like_points(np.random.default_rng(seed), beams=beams, azimuth_steps=2048)
        coords, _ = voxelize(pts, voxel)
        if abs(len(coords) - target) <= 0.05 * target:
            break
        beams = max(8, int(round(beams * target / max(len(coords), 1))))
    return coords


def _time(fn, repeat: int, clock=time.perf_counter) -> list[float]:
    ts = []
    for _ in range(repeat):
        t = clock()
        fn()
        ts.append(clock() - t)
    return ts


def calibrate_bn(model, scans) -> None:
    moms = {}
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            moms[m] = m.momentum
            m.reset_running_stats()
            m.momentum = None  # cumulative average
    model.train()
    with torch.no_grad():
        for c in scans:
            model(torch.from_numpy(c.astype(np.int64)))
    for m, mo in moms.items():
        m.momentum = mo
    model.eval()


def _set_algo(model, algo: str) -> None:
    for m in model.modules():
        if hasattr(m, "algo"):
            m.algo = algo


def _ctx(prec: str):
    if prec == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxels", type=int, default=30000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per config (min reported)")
    ap.add_argument("--arch", default="resunet_small2,resunet_small2_half")
    ap.add_argument("--algo", default="scatter", help="comma list: scatter, gather, scatter_autograd")
    ap.add_argument("--no-backward", action="store_true")
    ap.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="cpu = process CPU time (robust to time-slicing on a loaded machine; "
        "with --threads 1 it is the compute time)",
    )
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    archs = args.arch.split(",")
    algos = args.algo.split(",")
    precs = ("fp32", "bf16")

    scans = [make_scan(args.voxels, seed=s) for s in range(4)]
    test = scans[-1]
    ct = torch.from_numpy(test.astype(np.int64))
    load0 = os.getloadavg()[0]
    print(f"scan: {len(test)} voxels (BN calibration scans: {[len(s) for s in scans[:-1]]})")
    print(f"threads {args.threads}, torch {torch.__version__}, load average {load0:.2f}")
    res: dict = {
        "voxels": int(len(test)),
        "threads": args.threads,
        "torch": torch.__version__,
        "cmd": " ".join(sys.argv),
        "clock": args.clock,
        "runs": [],
    }

    # kernel-map construction alone (every forward pays it once per new scan)
    def maps():
        m = CoordinateManager(ct)
        for s_in, s_out in ((1, 2), (2, 4), (4, 8), (8, 24)):
            m.kernel_map("sub", s_in, s_in, 3)
            m.kernel_map("down", s_in, s_out, 3).pairs()
            m.kernel_map("up", s_out, s_in, 3).pairs()
            m.kernel_map("sub", s_in, s_in, 3).pairs()
        m.kernel_map("sub", 24, 24, 3).pairs()
        return m

    t_maps = _time(maps, args.repeat, clock)
    mgr = maps()
    strides = (1, 2, 4, 8, 24)
    occ = {s: mgr.kernel_map("sub", s, s, 3).n_pairs() / mgr.coordinate_set(s).n for s in strides}
    up_occ = {
        f"{b}->{a}": mgr.kernel_map("up", b, a, 3).n_pairs() / mgr.coordinate_set(a).n
        for a, b in ((1, 2), (2, 4), (4, 8), (8, 24))
    }
    sites = {s: mgr.coordinate_set(s).n for s in strides}
    print(f"kernel maps (all 13 of the net): {min(t_maps) * 1e3:.1f} ms; sites per stride {sites}")
    print("active neighbours per site (of 27), submanifold:", {k: round(v, 2) for k, v in occ.items()})
    print("  transposed (pairs per fine site):", {k: round(v, 2) for k, v in up_occ.items()})
    res["kernel_map_ms"] = min(t_maps) * 1e3
    res["sites"] = sites
    res["neighbours_per_site"] = occ
    res["transposed_pairs_per_site"] = up_occ

    models = {}
    outs = {}
    for arch in archs:
        model = build_network(arch)
        calibrate_bn(model, scans[:-1])
        models[arch] = model
        res.setdefault("params", {})[arch] = count_parameters(model)
        print(f"{arch}: {count_parameters(model):,} parameters")
        for algo in algos:
            _set_algo(model, algo)
            for prec in precs:
                with torch.no_grad(), _ctx(prec):
                    outs[(arch, algo, prec)] = model(ct)
        # bf16 vs fp32 deviation of the final L2-normalised features
        for algo in algos:
            a = outs[(arch, algo, "fp32")].double()
            b = outs[(arch, algo, "bf16")].double()
            cos = (a * b).sum(1)
            dev = (a - b).abs()
            idx = torch.randperm(len(a), generator=torch.Generator().manual_seed(0))[:2000]
            sa = a[idx] @ a.t()
            sa[torch.arange(len(idx)), idx] = -2
            sb = b[idx] @ b.t()
            sb[torch.arange(len(idx)), idx] = -2
            top = sa.topk(2, dim=1)
            d = {
                "arch": arch,
                "algo": algo,
                "cos_mean": float(cos.mean()),
                "cos_min": float(cos.min()),
                "cos_p01": float(torch.quantile(cos, 0.01)),
                "one_minus_cos_mean": float((1 - cos).mean()),
                "abs_dev_max": float(dev.max()),
                "abs_dev_mean": float(dev.mean()),
                # context: how close is a voxel's nearest other voxel in fp32 feature space
                "fp32_nn_gap_median": float((top.values[:, 0] - top.values[:, 1]).median()),
                "nn_agree": float((top.indices[:, 0] == sb.argmax(1)).double().mean()),
            }
            res.setdefault("bf16_deviation", []).append(d)
            print(
                f"  bf16 vs fp32 ({algo}): cosine mean {d['cos_mean']:.6f} min {d['cos_min']:.5f} "
                f"p1 {d['cos_p01']:.5f}; |dev| max {d['abs_dev_max']:.4f} mean {d['abs_dev_mean']:.5f}; "
                f"feature-NN agreement {d['nn_agree']:.3f} (fp32 top1-top2 gap median "
                f"{d['fp32_nn_gap_median']:.2e})"
            )
        for algo in algos[1:]:
            x = outs[(arch, algos[0], "fp32")]
            y = outs[(arch, algo, "fp32")]
            print(f"  fp32 {algos[0]} vs {algo}: max |dev| {float((x - y).abs().max()):.2e}")

    # timings: per config one warm-up run, then `repeat` timed runs; every run builds the
    # coordinate sets and kernel maps afresh (as for a new scan)
    configs = [(arch, algo, prec) for arch in archs for algo in algos for prec in precs]
    tf = {c: [] for c in configs}
    tb = {c: [] for c in configs}
    for arch, algo, prec in configs:
        model = models[arch]
        _set_algo(model, algo)
        w = torch.linspace(-1, 1, model.out_dim)
        for r in range(args.repeat + 1):
            model.eval()
            t = clock()
            with torch.no_grad(), _ctx(prec):
                model(ct)
            if r:
                tf[(arch, algo, prec)].append(clock() - t)
        if args.no_backward:
            continue
        model.train()
        for r in range(args.repeat + 1):
            t = clock()
            with _ctx(prec):
                y = model(ct)
            (y * w).sum().backward()
            if r:
                tb[(arch, algo, prec)].append(clock() - t)
            model.zero_grad(set_to_none=True)
        model.eval()
    print(
        f"\n{args.clock} times per scan (min / median of {args.repeat}), "
        f"load average now {os.getloadavg()[0]:.2f}:"
    )
    for c in configs:
        arch, algo, prec = c
        row = {
            "arch": arch,
            "algo": algo,
            "precision": prec,
            "forward_s": min(tf[c]),
            "forward_median_s": statistics.median(tf[c]),
            "fwd_bwd_s": min(tb[c]) if tb[c] else None,
            "fwd_bwd_median_s": statistics.median(tb[c]) if tb[c] else None,
        }
        res["runs"].append(row)
        fb = (
            f"fwd+bwd {min(tb[c]) * 1e3:6.0f} / {statistics.median(tb[c]) * 1e3:6.0f} ms"
            if tb[c]
            else ""
        )
        print(
            f"  {arch:20s} {algo:16s} {prec}: forward {min(tf[c]) * 1e3:6.0f} / "
            f"{statistics.median(tf[c]) * 1e3:6.0f} ms   {fb}"
        )
    res["load_average"] = [load0, os.getloadavg()[0]]
    if args.json:
        pathlib.Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
