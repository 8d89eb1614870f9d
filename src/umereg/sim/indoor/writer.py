"""Simulated indoor scenes written in the 3DMatch layout.

::

    OUT/cloud_bin_K.ply     fragment K, float32 x y z in the fragment frame (m)
    OUT/gt.log              pairs (i, j, n_fragments) + 4x4 T mapping cloud_bin_j into cloud_bin_i
    OUT/gt_overlap.log      "i j overlap" for the same pairs
    OUT/scene.json          seeds, camera, fusion parameters, fragment poses, statistics, timings

``OUT`` is one scene folder: :func:`umereg.datasets.threedmatch.load_3dmatch` reads it with
``root = gt_dir = OUT.parent`` (scene name = ``OUT.name``). The ground truth is exact:
``T = inv(T_world_i) @ T_world_j`` from the simulated fragment poses (``scene.json``
holds ``T_world_fragment`` of every fragment).
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np

from umereg.errors import InputError
from umereg.io import write_ply
from umereg.sim.indoor.fragments import TSDF_TRUNC, TSDF_VOXEL
from umereg.sim.indoor.pairs import OVERLAP_RADIUS, FragmentPair, fragment_pairs, make_scene_fragments
from umereg.sim.indoor.room import GENERATOR_VERSION

_BIN_RE = re.compile(r"^cloud_bin_([0-9]+)\.ply$")


def _fmt_row(row) -> str:
    return "\t".join(f"{float(v):.17g}" for v in row)


def write_gt_log(path, pairs: list[FragmentPair], n_fragments: int) -> None:
    """Write a 3DMatch ``gt.log``: per pair the header ``i j n_fragments`` and the 4x4
    ``T_target_source`` (maps fragment j into fragment i), full float64 precision."""
    lines = []
    for p in pairs:
        lines.append(f"{int(p.i)}\t{int(p.j)}\t{int(n_fragments)}")
        T = np.asarray(p.T_target_source, dtype=np.float64)
        lines.extend(_fmt_row(r) for r in T)
    Path(path).write_text("".join(ln + "\n" for ln in lines))


def write_gt_overlap(path, pairs: list[FragmentPair]) -> None:
    """Write ``gt_overlap.log``: one ``i j overlap`` line per pair."""
    Path(path).write_text("".join(f"{int(p.i)} {int(p.j)} {float(p.overlap):.6f}\n" for p in pairs))


def write_indoor_scene(out_dir, scene_seed: int, n_fragments: int, *, seed: int = 0, n_rooms: int | None = None,
                       camera="kinect", frames_per_fragment: int = 50, voxel_size: float = 0.025,
                       min_views: int = 3, fusion: str = "tsdf", min_overlap: float = 0.3, max_overlap: float = 1.0,
                       overlap_radius: float = OVERLAP_RADIUS, step_m: float = 0.015) -> Path:
    """Simulate scene ``scene_seed`` (walk ``seed``) as ``n_fragments`` fragments and write
    it in the 3DMatch layout under ``out_dir`` (see the module docstring). ``gt.log`` holds
    the pairs with ``min_overlap < overlap <= max_overlap`` (3DMatch: 0.3 - 1; 3DLoMatch:
    0.1 - 0.3). Returns ``out_dir``. Deterministic: the same arguments give identical files
(except the ``timings_s`` entry of ``scene.json``).
    Stale ``cloud_bin_K.ply`` files with ``K >= n_fragments`` are removed.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output path {out_dir} exists and is not a directory")
    for name, v in (("min_overlap", min_overlap), ("max_overlap", max_overlap)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not 0.0 <= v <= 1.0:
            raise InputError(f"{name} must be a number in [0, 1], got {v!r}")
    if min_overlap >= max_overlap:
        raise InputError(f"min_overlap ({min_overlap}) must be below max_overlap ({max_overlap})")
    t0 = time.perf_counter()
    sf = make_scene_fragments(scene_seed, n_fragments, seed=seed, n_rooms=n_rooms, camera=camera,
                              frames_per_fragment=frames_per_fragment, voxel_size=voxel_size, min_views=min_views,
                              fusion=fusion, step_m=step_m)
    t1 = time.perf_counter()
    all_pairs = fragment_pairs(sf, 0.0, 1.0, radius=overlap_radius)
    pairs = [p for p in all_pairs if min_overlap < p.overlap <= max_overlap]
    t2 = time.perf_counter()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create {out_dir}: {exc}") from exc
    for f in out_dir.iterdir():
        m = _BIN_RE.match(f.name)
        if m and int(m.group(1)) >= n_fragments:
            f.unlink()
    for fr in sf.fragments:
        write_ply(out_dir / f"cloud_bin_{fr.index}.ply", fr.points.astype(np.float32))
    write_gt_log(out_dir / "gt.log", pairs, len(sf.fragments))
    write_gt_overlap(out_dir / "gt_overlap.log", pairs)
    t3 = time.perf_counter()
    n_pts = [len(f) for f in sf.fragments]
    ov = np.array([p.overlap for p in all_pairs])
    cam = sf.camera
    meta = {
        "generator": "umereg.sim.indoor",
        "generator_version": GENERATOR_VERSION,
        "scene_seed": int(scene_seed),
        "seed": int(seed),
        "n_rooms": int(sf.scene.n_rooms),
        "n_fragments": len(sf.fragments),
        "frames_per_fragment": int(frames_per_fragment),
        "step_m": float(step_m),
        "camera": cam.to_dict(),
        "fusion": {"method": fusion, "voxel_size": float(voxel_size), "min_views": int(min_views),
                   **({"tsdf_voxel": TSDF_VOXEL, "tsdf_trunc": TSDF_TRUNC} if fusion == "tsdf" else {})},
        "overlap": {"definition": "fraction of the points of the smaller fragment with a point of the other "
                                  "fragment within radius after ground-truth alignment",
                    "radius": float(overlap_radius), "gt_log_range": [float(min_overlap), float(max_overlap)]},
        "ground_truth": "gt.log block 'i j n' + T: T = inv(T_world_i) @ T_world_j maps cloud_bin_j (source) into "
                        "cloud_bin_i (target)",
        "scene": sf.scene.summary(),
        "fragments": [{"index": f.index, "points": len(f), "frames": list(f.frames),
                       "T_world_fragment": [[float(v) for v in row] for row in f.T_world_fragment]}
                      for f in sf.fragments],
        "stats": {
            "points_per_fragment": {"min": int(min(n_pts)), "max": int(max(n_pts)),
                                    "mean": round(float(np.mean(n_pts)), 1)},
            "pairs_in_gt_log": len(pairs),
            "pairs_3dmatch_overlap_gt_0.3": int(np.sum(ov > 0.3)),
            "pairs_3dlomatch_overlap_0.1_0.3": int(np.sum((ov > 0.1) & (ov <= 0.3))),
        },
        "timings_s": {"simulate": round(t1 - t0, 3), "pairs": round(t2 - t1, 3), "write": round(t3 - t2, 3),
                      "per_fragment": round((t1 - t0) / max(len(sf.fragments), 1), 3)},
    }
    (out_dir / "scene.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out_dir
