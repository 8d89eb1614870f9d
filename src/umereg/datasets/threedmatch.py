"""3DMatch / 3DLoMatch fragments with the benchmark's ``gt.log`` files (or GeoTransformer's pickles).

``gt.log`` (per scene): a header line ``i j n_fragments`` then 4 lines of a 4x4 matrix;
T maps ``cloud_bin_j`` into ``cloud_bin_i``. So a pair's source is fragment j and its
target fragment i. ``gt_overlap.log`` (``i,j,overlap`` per line), when present beside it,
adds ``metadata["overlap"]``.

GeoTransformer's ``3DMatch.pkl`` / ``3DLoMatch.pkl``: dicts with ``pcd0, pcd1, rotation,
translation, scene_name, frag_id0, frag_id1, overlap``; (rotation, translation) maps pcd1
(source) into pcd0 (target), the same direction as gt.log.

Fragments are looked up under ``root`` by the first pattern that exists:
``{scene}/cloud_bin_{i}.ply`` (the official layout), ``{scene}_{i}.ply``,
``{scene}/cloud_bin_{i}.pth`` / ``.npy`` (GeoTransformer's ``test/{scene}/...``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from umereg.datasets.base import Pair, PairList, PointsFile, read_pair_pickle
from umereg.errors import InputError

FRAGMENT_PATTERNS = (
    "{scene}/cloud_bin_{i}.ply",
    "{scene}_{i}.ply",
    "{scene}/cloud_bin_{i}.pth",
    "{scene}/cloud_bin_{i}.npy",
    "test/{scene}/cloud_bin_{i}.pth",
)


def read_gt_log(path: str | Path) -> list[tuple[int, int, np.ndarray]]:
    """Entries ``(i, j, T)`` of a 3DMatch ``gt.log``; T maps fragment j into fragment i."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"gt.log {path} does not exist")
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise InputError(f"{path}: a gt.log holds blocks of 5 lines (header + 4x4), found {len(lines)} lines")
    out = []
    for k in range(0, len(lines), 5):
        head = lines[k]
        try:
            i, j = int(head[0]), int(head[1])
            T = np.array(lines[k + 1 : k + 5], dtype=np.float64)
        except (ValueError, IndexError) as exc:
            raise InputError(f"{path}: bad block at line {k + 1} ({exc})") from None
        if T.shape != (4, 4):
            raise InputError(f"{path}: bad matrix at line {k + 2}")
        out.append((i, j, T))
    return out


def _read_overlaps(path: Path) -> dict[tuple[int, int], float]:
    out: dict[tuple[int, int], float] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            tok = line.replace(",", " ").split()
            if len(tok) >= 3:
                out[(int(tok[0]), int(tok[1]))] = float(tok[2])
    return out


def fragment_path(root: Path, scene: str, i: int) -> Path:
    """First existing fragment path among ``FRAGMENT_PATTERNS`` (else the official one)."""
    for pat in FRAGMENT_PATTERNS:
        p = root / pat.format(scene=scene, i=i)
        if p.is_file():
            return p
    return root / FRAGMENT_PATTERNS[0].format(scene=scene, i=i)


def _pair(root: Path, scene: str, i_tgt: int, j_src: int, T: np.ndarray, bench: str, md: dict[str, Any]) -> Pair:
    meta = {"id": f"{scene}/{j_src}-{i_tgt}", "dataset": "3dmatch", "benchmark": bench, "scene": scene,
            "source_frame": j_src, "target_frame": i_tgt}
    meta.update(md)
    return Pair(PointsFile.of(fragment_path(root, scene, j_src)), PointsFile.of(fragment_path(root, scene, i_tgt)), T, meta)


def load_3dmatch(root: str | Path, gt_dir: str | Path, benchmark: str | None = None, scenes: list[str] | None = None) -> PairList:
    """All ``gt.log`` pairs under ``gt_dir`` (``gt_dir/<scene>/gt.log``; or ``gt_dir/<benchmark>/<scene>/gt.log``)."""
    root, gt_dir = Path(root), Path(gt_dir)
    if benchmark and (gt_dir / benchmark).is_dir():
        gt_dir = gt_dir / benchmark
    if not gt_dir.is_dir():
        raise InputError(f"3DMatch gt folder {gt_dir} does not exist")
    scene_dirs = sorted(p for p in gt_dir.iterdir() if (p / "gt.log").is_file())
    if (gt_dir / "gt.log").is_file():
        scene_dirs = [gt_dir]
    if scenes:
        scene_dirs = [p for p in scene_dirs if p.name in scenes]
    if not scene_dirs:
        raise InputError(f"no <scene>/gt.log under {gt_dir}")
    bench = benchmark or gt_dir.name
    pairs = []
    for sd in scene_dirs:
        overlaps = _read_overlaps(sd / "gt_overlap.log")
        for i, j, T in read_gt_log(sd / "gt.log"):
            md = {"overlap": overlaps[(i, j)]} if (i, j) in overlaps else {}
            pairs.append(_pair(root, sd.name, i, j, T, bench, md))
    return PairList(f"3dmatch:{bench}", pairs, {"format": "gt_log", "list": str(gt_dir)})


def load_3dmatch_pickle(root: str | Path, path: str | Path) -> PairList:
    """GeoTransformer ``3DMatch.pkl`` / ``3DLoMatch.pkl`` (T maps pcd1 / frag_id1 into pcd0 / frag_id0)."""
    root, path = Path(root), Path(path)
    entries = read_pair_pickle(path)
    pairs = []
    for e in entries:
        try:
            T = np.eye(4)
            T[:3, :3] = np.asarray(e["rotation"], dtype=np.float64)
            T[:3, 3] = np.asarray(e["translation"], dtype=np.float64).reshape(3)
            scene, i0, i1 = e["scene_name"], int(e["frag_id0"]), int(e["frag_id1"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{path}: entries must hold rotation, translation, scene_name, frag_id0/1 ({exc})") from None
        md = {"overlap": float(e["overlap"])} if "overlap" in e else {}
        pairs.append(_pair(root, scene, i0, i1, T, path.stem, md))
    return PairList(f"3dmatch:{path.stem}", pairs, {"format": "geotransformer_pickle", "list": str(path)})
