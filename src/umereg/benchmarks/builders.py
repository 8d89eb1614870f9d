"""Benchmark builders: the paper's problem sets from any KITTI-layout dataset with poses.

Protocols (method.md §4; where the paper is silent, the reference's shipped lists were
measured and the protocol below reproduces them):

* ``kitti`` — chains per distance band. The reference's KITTI test list is five sweeps
  over each sequence, one per band [5,10), [10,20), [20,30), [30,40), [40,50) m: from
  source frame i the target is a frame j > i drawn uniformly among the frames where the
  vehicle passes through the band (before it first leaves the band's far edge), and the
  next source is j + 1. Hence "pairs <= 50 m apart", median ~11 m.
* ``rotkitti`` — real pose-derived pairs binned by the single-angle rotation
  arccos((tr R - 1) / 2): [30,60), [60,90), [90,120), [120,150), [150,180]; 200 + 4 x 100
  problems drawn uniformly without replacement from all pairs <= 50 m apart. A bin with
  too few real candidates keeps all it has (the manifest says so), or, with
  ``augment=True``, is filled with real pairs whose *source* is rotated about its own
  sensor's z axis by an extra yaw chosen so the total rotation falls in the bin
  (``metadata["augmented"]``, ``metadata["extra_yaw_deg"]``, and the JSONL record's
  ``source_transform``; the ground truth T already includes the rotation).
* ``lokitti`` — pairs with measured overlap in [min_overlap, max_overlap] = [0.05, 0.30]
  among pairs 10-75 m apart (the reference LoKITTI list spans 20-75 m), drawn at random.
* ``consecutive`` — (i, i + step) pairs, for smoke tests.

Overlap is measured, never guessed: the share of source points (voxelised at 0.3 m) that
have a target point (voxelised likewise) within 0.6 m after the ground truth.

Every builder writes ``{name}.jsonl`` (+ the generic ``{name}.txt`` when no pair is
augmented) and ``{name}.manifest.json`` with the generator version, seed, parameters and
the composition (pairs per bin, requested vs found).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from umereg import __version__
from umereg.datasets.base import read_points_file
from umereg.datasets.kitti import KittiOdometry
from umereg.datasets.lists import pair_record, write_jsonl, write_pair_list
from umereg.errors import InputError
from umereg.geometry import KDTree, invert_T, make_T, rotation_angle_deg, rotation_z, transform_points, voxel_downsample

BUILDER_VERSION = "1"
KITTI_BANDS: tuple[tuple[float, float], ...] = ((5, 10), (10, 20), (20, 30), (30, 40), (40, 50))
ROT_BINS: tuple[tuple[float, float], ...] = ((30, 60), (60, 90), (90, 120), (120, 150), (150, 180))
ROT_COUNTS: tuple[int, ...] = (200, 100, 100, 100, 100)
KINDS = ("kitti", "rotkitti", "lokitti", "consecutive")


def bin_label(lo: float, hi: float, last: bool = False) -> str:
    return f"[{lo:g},{hi:g}{']' if last else ')'}"


# --------------------------------------------------------------------------- overlap


def overlap_ratio(
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    voxel: float = 0.3,
    radius: float = 0.6,
    n_threads: int = 0,
) -> float:
    """Share of voxelised source points with a voxelised target point within ``radius`` after T."""
    s = voxel_downsample(np.asarray(source, dtype=np.float64), voxel)[0] if voxel > 0 else np.asarray(source)
    t = voxel_downsample(np.asarray(target, dtype=np.float64), voxel)[0] if voxel > 0 else np.asarray(target)
    if len(s) == 0 or len(t) == 0:
        return 0.0
    d, _ = KDTree(t, n_threads).nearest(transform_points(T_target_source, s))
    return float(np.mean(d <= radius))


class ScanCache:
    """Voxelised scans and their kd-trees, LRU-cached per (sequence, frame)."""

    def __init__(self, odo: KittiOdometry, voxel: float = 0.3, max_items: int = 256, n_threads: int = 0):
        self.odo, self.voxel, self.max_items, self.n_threads = odo, voxel, max_items, n_threads
        self._items: OrderedDict[tuple[str, int], tuple[np.ndarray, KDTree]] = OrderedDict()

    def get(self, seq: str, frame: int) -> tuple[np.ndarray, KDTree]:
        key = (seq, int(frame))
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        pts = voxel_downsample(read_points_file(self.odo.scan_path(seq, frame)), self.voxel)[0]
        item = (pts, KDTree(pts, self.n_threads))
        self._items[key] = item
        if len(self._items) > self.max_items:
            self._items.popitem(last=False)
        return item

    def overlap(self, seq: str, src: int, tgt: int, T: np.ndarray, radius: float = 0.6) -> float:
        s, _ = self.get(seq, src)
        _, tree = self.get(seq, tgt)
        d, _ = tree.nearest(transform_points(T, s))
        return float(np.mean(d <= radius))

    def overlap_file(self, source_file: str | Path, seq: str, tgt: int, T: np.ndarray, radius: float = 0.6) -> float:
        """Overlap of a source scan file (not one of the sequence's frames) with frame ``tgt``."""
        s = voxel_downsample(read_points_file(source_file), self.voxel)[0]
        _, tree = self.get(seq, tgt)
        if len(s) == 0:
            return 0.0
        d, _ = tree.nearest(transform_points(T, s))
        return float(np.mean(d <= radius))


# --------------------------------------------------------------------------- pairs


@dataclass
class BuiltPair:
    sequence: str
    source_frame: int
    target_frame: int
    T_target_source: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    source_transform: np.ndarray | None = None
    # a source scan written for this pair (e.g. a tilted or FOV-limited sweep of the
    # source frame) instead of the sequence's own scan file; ``id_suffix`` tags its id
    source_file: Path | None = None
    id_suffix: str = ""

    @property
    def id(self) -> str:
        base = f"{self.sequence}/{self.source_frame:06d}-{self.target_frame:06d}"
        return base + ("+rot" if self.source_transform is not None else "") + self.id_suffix


def _valid_frames(odo: KittiOdometry, seq: str) -> np.ndarray:
    """Boolean mask over pose indices of frames whose scan exists."""
    P = odo.poses(seq)
    mask = np.zeros(len(P), dtype=bool)
    frames = [f for f in odo.frames(seq) if f < len(P)]
    mask[frames] = True
    return mask


def _pose_pair(odo: KittiOdometry, seq: str, i: int, j: int, **md: Any) -> BuiltPair:
    T = odo.T(seq, i, j)
    meta = {"sequence": seq, "source_frame": int(i), "target_frame": int(j),
            "distance_m": float(np.linalg.norm(T[:3, 3])), "rotation_deg": float(rotation_angle_deg(T[:3, :3])),
            "frame_gap": int(j - i)}
    meta.update(md)
    return BuiltPair(seq, int(i), int(j), T, meta)


def candidate_pairs(
    poses: np.ndarray,
    valid: np.ndarray | None = None,
    min_distance: float = 0.0,
    max_distance: float = 50.0,
    min_rotation: float = 0.0,
    min_gap: int = 1,
    chunk: int = 512,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All frame pairs i < j (gap >= min_gap) with distance in [min, max] and rotation >= min_rotation.

    Returns ``(i, j, distance_m, rotation_deg)`` arrays.
    """
    F = len(poses)
    p = poses[:, :3, 3]
    R = poses[:, :3, :3]
    valid = np.ones(F, dtype=bool) if valid is None else valid
    out_i, out_j, out_d, out_r = [], [], [], []
    for a in range(0, F, chunk):
        b = min(F, a + chunk)
        d = np.linalg.norm(p[None, :, :] - p[a:b, None, :], axis=-1)  # (c, F)
        tr = np.einsum("ikl,jkl->ij", R[a:b], R)  # tr(R_j^T R_i)
        rot = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
        ii = np.arange(a, b)[:, None]
        jj = np.arange(F)[None, :]
        ok = (jj - ii >= min_gap) & (d >= min_distance) & (d <= max_distance) & (rot >= min_rotation)
        ok &= valid[a:b, None] & valid[None, :]
        ci, cj = np.nonzero(ok)
        out_i.append(ci + a)
        out_j.append(cj)
        out_d.append(d[ci, cj])
        out_r.append(rot[ci, cj])
    cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)  # noqa: E731
    return cat(out_i, np.int64), cat(out_j, np.int64), cat(out_d, np.float64), cat(out_r, np.float64)


def build_kitti_pairs(
    odo: KittiOdometry,
    sequences: Sequence[str],
    bands: Sequence[tuple[float, float]] = KITTI_BANDS,
    start: int = 0,
    max_gap: int = 1000,
    seed: int = 0,
) -> list[BuiltPair]:
    """KITTI-style pairs: one chain per distance band and sequence (module docstring)."""
    rng = np.random.default_rng(seed)
    out: list[BuiltPair] = []
    for lo, hi in bands:
        for seq in sequences:
            P = odo.poses(seq)
            valid = _valid_frames(odo, seq)
            pos = P[:, :3, 3]
            F = len(P)
            i = int(start)
            while i < F - 1:
                if not valid[i]:
                    i += 1
                    continue
                end = min(F, i + 1 + max_gap)
                d = np.linalg.norm(pos[i + 1 : end] - pos[i], axis=1)
                beyond = np.nonzero(d >= hi)[0]
                stop = beyond[0] if len(beyond) else len(d)
                cand = np.nonzero((d[:stop] >= lo) & valid[i + 1 : i + 1 + stop])[0]
                if len(cand) == 0:
                    i += 1
                    continue
                j = i + 1 + int(cand[rng.integers(len(cand))])
                out.append(_pose_pair(odo, seq, i, j, distance_band=bin_label(lo, hi)))
                i = j + 1
    return out


def _yaw_into_bin(R: np.ndarray, lo: float, hi: float, rng: np.random.Generator, last: bool, tries: int = 500) -> float | None:
    """A random yaw psi with angle(R . Rz(-psi)) in the bin, or None."""
    for _ in range(tries):
        psi = float(rng.uniform(-180.0, 180.0))
        a = float(rotation_angle_deg(R @ rotation_z(-psi)))
        if lo <= a < hi or (last and a == hi):
            return psi
    return None


def build_rotation_pairs(
    odo: KittiOdometry,
    sequences: Sequence[str],
    bins: Sequence[tuple[float, float]] = ROT_BINS,
    counts: Sequence[int] = ROT_COUNTS,
    min_distance: float = 0.0,
    max_distance: float = 50.0,
    min_gap: int = 1,
    augment: bool = False,
    seed: int = 0,
) -> tuple[list[BuiltPair], dict[str, Any]]:
    """RotKITTI-style pairs binned by rotation; returns ``(pairs, composition)``."""
    if len(bins) != len(counts):
        raise InputError("rotation bins and counts must have the same length")
    rng = np.random.default_rng(seed)
    cands = []
    for seq in sequences:
        i, j, d, r = candidate_pairs(odo.poses(seq), _valid_frames(odo, seq), min_distance, max_distance, 0.0, min_gap)
        cands.append((seq, i, j, d, r))
    all_r = np.concatenate([c[4] for c in cands]) if cands else np.zeros(0)
    seq_of = np.concatenate([np.full(len(c[1]), k) for k, c in enumerate(cands)]) if cands else np.zeros(0, int)
    all_i = np.concatenate([c[1] for c in cands]) if cands else np.zeros(0, int)
    all_j = np.concatenate([c[2] for c in cands]) if cands else np.zeros(0, int)
    out: list[BuiltPair] = []
    comp: dict[str, Any] = {}
    for b, ((lo, hi), n) in enumerate(zip(bins, counts)):
        last = b == len(bins) - 1
        label = bin_label(lo, hi, last)
        inb = np.nonzero((all_r >= lo) & ((all_r < hi) | (last & (all_r <= hi))))[0]
        take = inb[rng.permutation(len(inb))[: int(n)]] if len(inb) else inb
        for k in np.sort(take):
            seq = cands[seq_of[k]][0]
            out.append(_pose_pair(odo, seq, int(all_i[k]), int(all_j[k]), rotation_bin=label, augmented=False))
        n_aug = 0
        short = int(n) - len(take)
        if short > 0 and augment and len(all_r):
            pool = rng.permutation(len(all_r))
            for k in pool:
                if n_aug >= short:
                    break
                seq = cands[seq_of[k]][0]
                base = _pose_pair(odo, seq, int(all_i[k]), int(all_j[k]))
                psi = _yaw_into_bin(base.T_target_source[:3, :3], lo, hi, rng, last)
                if psi is None:
                    continue
                S = make_T(rotation_z(psi), np.zeros(3))
                T = base.T_target_source @ invert_T(S)
                md = dict(base.metadata)
                md.update(rotation_bin=label, augmented=True, extra_yaw_deg=psi,
                          pose_rotation_deg=base.metadata["rotation_deg"],
                          rotation_deg=float(rotation_angle_deg(T[:3, :3])),
                          distance_m=float(np.linalg.norm(T[:3, 3])))
                out.append(BuiltPair(seq, base.source_frame, base.target_frame, T, md, S))
                n_aug += 1
        comp[label] = {"requested": int(n), "candidates": int(len(inb)), "real": int(len(take)), "augmented": n_aug,
                       "total": int(len(take)) + n_aug}
    return out, comp


def build_low_overlap_pairs(
    odo: KittiOdometry,
    sequences: Sequence[str],
    n: int = 500,
    min_overlap: float = 0.05,
    max_overlap: float = 0.30,
    min_distance: float = 10.0,
    max_distance: float = 75.0,
    min_gap: int = 1,
    max_evals: int | None = None,
    voxel: float = 0.3,
    radius: float = 0.6,
    cache: ScanCache | None = None,
    seed: int = 0,
) -> tuple[list[BuiltPair], dict[str, Any]]:
    """LoKITTI-style pairs: random candidates whose measured overlap is in range."""
    rng = np.random.default_rng(seed)
    cache = cache or ScanCache(odo, voxel)
    cands = []
    for seq in sequences:
        i, j, _, _ = candidate_pairs(odo.poses(seq), _valid_frames(odo, seq), min_distance, max_distance, 0.0, min_gap)
        cands += [(seq, int(a), int(b)) for a, b in zip(i, j)]
    order = rng.permutation(len(cands))
    max_evals = max_evals if max_evals is not None else max(20 * n, 200)
    out: list[BuiltPair] = []
    evals = 0
    for k in order:
        if len(out) >= n or evals >= max_evals:
            break
        seq, a, b = cands[k]
        T = odo.T(seq, a, b)
        ov = cache.overlap(seq, a, b, T, radius)
        evals += 1
        if min_overlap <= ov <= max_overlap:
            out.append(_pose_pair(odo, seq, a, b, overlap=round(ov, 4)))
    out.sort(key=lambda p: (p.sequence, p.source_frame, p.target_frame))
    comp = {"requested": int(n), "found": len(out), "candidates": len(cands), "evaluated": evals}
    return out, comp


def build_consecutive_pairs(
    odo: KittiOdometry, sequences: Sequence[str], step: int = 1, stride: int = 1, n: int | None = None
) -> list[BuiltPair]:
    """(i, i + step) pairs every ``stride`` frames (smoke tests)."""
    out: list[BuiltPair] = []
    for seq in sequences:
        valid = _valid_frames(odo, seq)
        for i in range(0, len(valid) - step, max(1, stride)):
            if valid[i] and valid[i + step]:
                out.append(_pose_pair(odo, seq, i, i + step))
                if n is not None and len(out) >= n:
                    return out
    return out


# --------------------------------------------------------------------------- writing


def add_overlaps(pairs: list[BuiltPair], cache: ScanCache, radius: float = 0.6) -> None:
    """Measure and store ``metadata["overlap"]`` of every pair that lacks it."""
    for p in pairs:
        if "overlap" in p.metadata:
            continue
        if p.source_transform is not None:
            # overlap is rotation-invariant: measure on the un-rotated pose pair
            T = p.T_target_source @ p.source_transform
        else:
            T = p.T_target_source
        if p.source_file is not None:
            p.metadata["overlap"] = round(cache.overlap_file(p.source_file, p.sequence, p.target_frame, T, radius), 4)
            continue
        p.metadata["overlap"] = round(cache.overlap(p.sequence, p.source_frame, p.target_frame, T, radius), 4)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_benchmark(
    out_dir: str | Path,
    name: str,
    pairs: list[BuiltPair],
    odo: KittiOdometry,
    manifest: dict[str, Any],
) -> Path:
    """Write ``{name}.jsonl`` (+ ``{name}.txt`` when nothing is augmented) and ``{name}.manifest.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    root = odo.root.resolve()

    def rel(p: Path) -> str:
        return os.path.relpath(Path(p).resolve(), root).replace(os.sep, "/")

    records, rows = [], []
    seen: dict[str, int] = {}
    for p in pairs:
        src = rel(p.source_file if p.source_file is not None else odo.scan_path(p.sequence, p.source_frame))
        tgt = rel(odo.scan_path(p.sequence, p.target_frame))
        md = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in p.metadata.items()}
        pid = p.id
        seen[pid] = seen.get(pid, 0) + 1
        if seen[pid] > 1:
            pid = f"{pid}#{seen[pid]}"
        records.append(pair_record(pid, src, tgt, p.T_target_source, md, p.source_transform))
        rows.append((src, tgt, p.T_target_source))
    jsonl = out_dir / f"{name}.jsonl"
    write_jsonl(jsonl, records)
    files = {"jsonl": jsonl.name}
    txt = out_dir / f"{name}.txt"
    if all(p.source_transform is None for p in pairs):
        write_pair_list(txt, rows, header=f"umereg make-benchmark {name}: paths relative to the dataset root")
        files["txt"] = txt.name
    elif txt.exists():
        txt.unlink()
    dist = np.array([p.metadata.get("distance_m", np.nan) for p in pairs]) if pairs else np.zeros(0)
    rot = np.array([p.metadata.get("rotation_deg", np.nan) for p in pairs]) if pairs else np.zeros(0)
    ov = np.array([p.metadata.get("overlap", np.nan) for p in pairs], dtype=float) if pairs else np.zeros(0)

    def rng_of(a: np.ndarray) -> list[float] | None:
        a = a[np.isfinite(a)]
        return [round(float(a.min()), 3), round(float(np.median(a)), 3), round(float(a.max()), 3)] if len(a) else None

    man = {
        "generator": "umereg.benchmarks.builders",
        "generator_version": BUILDER_VERSION,
        "umereg_version": __version__,
        "name": name,
        "n_pairs": len(pairs),
        "n_augmented": int(sum(p.source_transform is not None for p in pairs)),
        "distance_m_min_median_max": rng_of(dist),
        "rotation_deg_min_median_max": rng_of(rot),
        "overlap_min_median_max": rng_of(ov),
        "frame_convention": "T_target_source maps source points into the target frame; source = earlier frame",
        **manifest,
        "files": files,
        "sha256": {k: _sha256(out_dir / v) for k, v in files.items()},
    }
    mpath = out_dir / f"{name}.manifest.json"
    mpath.write_text(json.dumps(man, indent=2) + "\n")
    return jsonl


def make_benchmarks(
    odo: KittiOdometry,
    out_dir: str | Path,
    kinds: Sequence[str] = ("kitti", "rotkitti", "lokitti"),
    sequences: Sequence[str] | None = None,
    seed: int = 0,
    augment_rotation: bool = False,
    measure_overlap: bool = True,
    prefix: str = "",
    rot_counts: Sequence[int] = ROT_COUNTS,
    lo_count: int = 500,
    kitti_start: int = 0,
    consecutive_step: int = 1,
    consecutive_n: int | None = 100,
    extra_manifest: dict[str, Any] | None = None,
    lo_params: dict[str, Any] | None = None,
    rot_params: dict[str, Any] | None = None,
    root_label: str | None = None,
) -> dict[str, Path]:
    """Build the requested problem sets; returns ``{kind: jsonl path}``.

    ``root_label`` replaces the dataset root's path in the manifests (so builds in
    different folders are byte-identical).
    """
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise InputError(f"unknown benchmark kind(s) {unknown}; choose from {', '.join(KINDS)}")
    seqs = [odo.seq_name(s) for s in (sequences or odo.sequences)]
    cache = ScanCache(odo)
    base = {"seed": int(seed), "dataset": {"name": odo.name, "root": root_label or str(odo.root), "sequences": seqs},
            "overlap_definition": "share of source points (0.3 m voxels) with a target point (0.3 m voxels) within 0.6 m after GT",
            **(extra_manifest or {})}
    out: dict[str, Path] = {}
    for kind in kinds:
        name = f"{prefix}{kind}"
        if kind == "kitti":
            pairs = build_kitti_pairs(odo, seqs, start=kitti_start, seed=seed)
            bands = {bin_label(lo, hi): 0 for lo, hi in KITTI_BANDS}
            for p in pairs:
                bands[p.metadata["distance_band"]] += 1
            man = {"kind": kind, "parameters": {"bands_m": [list(b) for b in KITTI_BANDS], "start": kitti_start,
                                                "max_gap": 1000}, "composition": bands}
        elif kind == "rotkitti":
            rp = dict(rot_params or {})
            pairs, comp = build_rotation_pairs(odo, seqs, counts=rot_counts, augment=augment_rotation, seed=seed, **rp)
            man = {"kind": kind, "parameters": {"bins_deg": [list(b) for b in ROT_BINS], "counts": list(rot_counts),
                                                "augment": augment_rotation, "max_distance": 50.0, **rp},
                   "composition": comp}
        elif kind == "lokitti":
            lp = dict(lo_params or {})
            pairs, comp = build_low_overlap_pairs(odo, seqs, n=lo_count, cache=cache, seed=seed, **lp)
            params = {"n": lo_count, "min_overlap": 0.05, "max_overlap": 0.30, "min_distance": 10.0,
                      "max_distance": 75.0, **lp}
            man = {"kind": kind, "parameters": params, "composition": comp}
        else:
            pairs = build_consecutive_pairs(odo, seqs, step=consecutive_step, n=consecutive_n)
            man = {"kind": kind, "parameters": {"step": consecutive_step, "n": consecutive_n}}
        if measure_overlap:
            add_overlaps(pairs, cache)
        out[kind] = write_benchmark(out_dir, name, pairs, odo, {**base, **man})
    return out
