"""Descriptor CPU time and fp32 vs bf16 d_pF nearest-neighbour search on a real KITTI pair.

    .venv/bin/python scripts/bench_matching_precision.py
"""
import numpy as np, time, torch
from umereg.io import read_points
from umereg.geometry import voxel_downsample
from umereg.coloring.geometric import GeometricColoring
from umereg.ume.descriptors import local_ume
from umereg.ume.distance import grassmann_bases, projection_vectors, dpf_nearest
g = GeometricColoring(); rng = np.random.default_rng(0)
V = []
for f in ("000005", "000000"):
    p = voxel_downsample(read_points(f"/work/shared/data/kitti/sequences/00/velodyne/{f}.bin"), 0.3, snap_to_centre=True)[0]
    p = p - p.mean(0); feats = g(p)
    kp = p[rng.choice(len(p), 10000, replace=False)]
    t = time.process_time(); H, ok = local_ume(p, feats, kp, radius=5.0, max_nn=750); print("desc cpu", time.process_time() - t)
    V.append(projection_vectors(grassmann_bases(H[ok])))
for prec in ("fp32", "bf16", "fp32", "bf16"):
    t = time.process_time(); w = time.time(); r = dpf_nearest(V[0], V[1], 2048, prec); print(prec, "cpu", time.process_time() - t, "wall", time.time() - w)
    if prec == "fp32": ref = r
    else: print("argmax agree", np.mean(r[0] == ref[0]), "max d diff where agree", np.abs(r[1] - ref[1])[r[0] == ref[0]].max(), "d worse by", np.median(r[1] - ref[1]))
