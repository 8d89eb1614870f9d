"""Indoor training pairs for the learned coloring: simulated 3DMatch-style fragment pairs.

The indoor counterpart of the LiDAR pairs of ``umereg.training.data`` (``data.kind =
"indoor"``, settings in ``data.indoor``). A pair is ``(src SEM points, tgt SEM points,
T_target_source)``, each cloud in its own (randomly rotated) fragment frame:

1. every scene ``s`` of ``data.world_seeds`` (all < 1000: 1000-1003 are the held-out rooms
   of the fixed benchmark lists, ``umereg.sim.indoor.lists``) is scanned **once** by a
   hand-held walk (``umereg.sim.indoor.make_scene_fragments(s, n_fragments, seed=walk_seed)``,
   TSDF-fused 50-frame fragments in the frame of their first camera); its fragments and the
   overlap of every fragment pair are cached per scene (``<cache_dir>/indoor_scenes/``), so
   the ~16 pairs drawn from a scene cost one simulation;
2. a pair spec (:class:`IndoorPairSpec`, deterministic in ``(seed, split, index)``) names a
   scene, a band -- ``"match"`` (overlap above ``min_overlap``, 3DMatch) or ``"lomatch"``
   (``lo_overlap``, 3DLoMatch; a share ``lo_share`` of the pairs) -- and a rank: the pair is
   entry ``rank`` of a seeded permutation of that scene's fragment pairs in the band (so
   the pairs of a scene differ until the band is used up); the band falls back to the other
   one when a scene has no pair in it;
3. the source is the later fragment ``j`` and the target ``i`` (the ``gt.log`` direction)
   or, for ``swap``, the other way round; each fragment is rotated about its origin (the
   first camera) by an independent uniform random rotation (``rotation = "so3"``; the
   rotations are folded into T: ``T' = R_t T R_s^-1``), then SEM (``data.sem_method``,
   ``mls`` as the ``indoor`` preset's ``auto`` SEM picks for fragments) at ``data.voxel_size``
   (2.5 cm) and an optional crop to ``data.crop_radius`` around the fragment origin.

Why SO(3): a fragment's frame is the camera frame of its first depth image (z forward,
y down), whose gravity direction varies with the hand-held camera's pitch (5-30 deg
here) and roll, and 3DMatch-style benchmarks (the simulated lists as well as real
3DMatch, and its rotated variants) give the fragments in those camera frames with no
common up-axis; the coloring must therefore be invariant to any rotation, which a
sparse-conv network only learns from rotated examples. After the first epoch a cached
pair is rotated again by a fresh pair of rotations (``reaugment_pair``): by default the
rotated raw fragments go through SEM again (``reaugment_sem``), so later epochs see SEM
output as at inference.

Cache: pairs are ``.npz`` files keyed by :func:`indoor_spec_key` (the spec plus every
parameter that determines the pair: simulator settings and version, bands, SEM, rho, crop),
in the same :class:`umereg.training.data.PairCache` as the LiDAR pairs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from umereg.errors import InputError
from umereg.geometry import invert_T, transform_points, voxel_downsample

__all__ = [
    "IndoorPairSpec",
    "indoor_pair_specs",
    "indoor_spec_key",
    "scene_key",
    "scene_fragments",
    "generate_indoor_pair",
    "rotate_pair",
    "random_rotation",
    "reaugment_pair",
]

INDOOR_DATA_VERSION = 1
WALK_STEP_M = 0.015  # the simulator's walking step per frame (its default), part of the keys
BANDS = ("match", "lomatch")
_IDENTITY_Q = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class IndoorPairSpec:
    scene_seed: int
    walk_seed: int
    band: str  # "match" (3DMatch band) or "lomatch" (3DLoMatch band)
    rank: int  # entry of the scene's seeded permutation of its fragment pairs in the band
    swap: bool  # False: source = later fragment j, target = i (gt.log direction)
    rot_src: tuple[float, float, float, float] = _IDENTITY_Q  # unit quaternion (x, y, z, w)
    rot_tgt: tuple[float, float, float, float] = _IDENTITY_Q

    def key_dict(self) -> dict:
        return asdict(self)


def random_rotation(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A uniformly distributed rotation on SO(3) as a unit quaternion (x, y, z, w), rounded
    to 7 decimals (re-normalised where it is used)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    if q[3] < 0:  # q and -q are the same rotation
        q = -q
    return tuple(round(float(v), 7) for v in q)


def quat_matrix(q) -> np.ndarray:
    """3x3 rotation matrix of a (not necessarily unit) quaternion (x, y, z, w)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotate_pair(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, R_src: np.ndarray, R_tgt: np.ndarray):
    """Rotate ``src`` by ``R_src`` and ``tgt`` by ``R_tgt`` (3x3, about each cloud's origin)
    and fold the rotations into ``T``: returns ``(src', tgt', T')``."""
    Rs = np.eye(4)
    Rs[:3, :3] = R_src
    Rt = np.eye(4)
    Rt[:3, :3] = R_tgt
    return transform_points(Rs, src), transform_points(Rt, tgt), Rt @ T @ invert_T(Rs)


def indoor_pair_specs(cfg, split: str, n: int, seed: int) -> list[IndoorPairSpec]:
    """``n`` deterministic indoor pair specs for ``split`` ("train" or "val") of the
    ``DataConfig`` ``cfg``. Pair ``i`` uses scene ``scenes[i % len(scenes)]`` (round robin:
    every scene gives the same number of pairs and consecutive pairs come from different
    scenes)."""
    if split not in ("train", "val"):
        raise InputError(f"split must be 'train' or 'val', got {split!r}")
    ind = cfg.indoor
    scenes = cfg.world_seeds if split == "train" else cfg.val_world_seeds
    if n > 0 and not scenes:
        raise InputError(f"no scene seeds for split {split!r}")
    rng = np.random.default_rng([int(seed), 0 if split == "train" else 1, 0x1D0A])
    visits: dict[tuple[int, str], int] = {}
    out = []
    for i in range(n):
        s = int(scenes[i % len(scenes)])
        band = "lomatch" if rng.random() < ind.lo_share else "match"
        rank = visits.get((s, band), 0)
        visits[(s, band)] = rank + 1
        swap = bool(rng.random() < 0.5)
        q_s, q_t = random_rotation(rng), random_rotation(rng)  # drawn always: the stream does not depend on rotation
        if ind.rotation == "none":
            q_s = q_t = _IDENTITY_Q
        out.append(IndoorPairSpec(s, int(ind.walk_seed), band, rank, swap, q_s, q_t))
    return out


def _scene_params(cfg) -> dict:
    from umereg.sim.indoor import GENERATOR_VERSION

    ind = cfg.indoor
    return {"gen": GENERATOR_VERSION, "n_fragments": ind.n_fragments, "frames": ind.frames_per_fragment,
            "n_rooms": ind.n_rooms, "camera": ind.camera.strip().lower(), "stride": ind.camera_stride,
            "fusion": ind.fusion, "fragment_voxel": ind.fragment_voxel, "min_views": ind.min_views,
            "step_m": WALK_STEP_M}


def scene_key(scene_seed: int, walk_seed: int, cfg) -> str:
    blob = json.dumps({"v": INDOOR_DATA_VERSION, "scene": int(scene_seed), "walk": int(walk_seed),
                       **_scene_params(cfg)}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def indoor_spec_key(spec: IndoorPairSpec, cfg) -> str:
    """Cache key of an indoor pair: the spec and everything else that determines the pair."""
    ind = cfg.indoor
    blob = json.dumps({"kind": "indoor", "v": INDOOR_DATA_VERSION, "spec": spec.key_dict(),
                       "scene": _scene_params(cfg), "min_overlap": ind.min_overlap,
                       "lo_overlap": list(ind.lo_overlap), "sem": cfg.sem_method, "rho": cfg.voxel_size,
                       "crop": cfg.crop_radius}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------- scene cache


@dataclass
class SceneData:
    """One scanned scene: fragment points (fragment frames), poses and pair overlaps."""

    scene_seed: int
    points: list[np.ndarray]  # per fragment (n_k, 3) float64
    T_world: np.ndarray  # (F, 4, 4) T_world_fragment
    pairs: np.ndarray  # (P, 3): i, j (i < j), overlap, for every pair with overlap > 0


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def _scene_lock(path: Path, wait_for: Path, timeout: float = 3600.0):
    """Hold ``path`` (an O_EXCL lock file holding our pid) while the scene is simulated;
    another process that finds it waits until ``wait_for`` appears or the holder dies."""
    t0 = time.time()
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if wait_for.is_file():
                yield False
                return
            try:
                pid = int(path.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and not _pid_alive(pid):
                with contextlib.suppress(OSError):
                    path.unlink()
                continue
            if time.time() - t0 > timeout:
                raise TimeoutError(f"{path} held for more than {timeout:.0f} s") from None
            time.sleep(0.5)
            continue
        try:
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            yield True
        finally:
            with contextlib.suppress(OSError):
                path.unlink()
        return


_SCENES: dict[str, SceneData] = {}  # a few recently read scenes (re-augmentation reads them every step)
_SCENES_MAX = 8


def _load_scene(path: Path, scene_seed: int) -> SceneData:
    key = str(path)
    if key in _SCENES:
        _SCENES[key] = _SCENES.pop(key)  # most recently used last
        return _SCENES[key]
    with np.load(path) as z:
        pts = z["points"].astype(np.float64)
        off = z["offsets"]
        sd = SceneData(scene_seed, [pts[off[k]:off[k + 1]] for k in range(len(off) - 1)],
                       z["T_world"].astype(np.float64), z["pairs"].astype(np.float64))
    _SCENES[key] = sd
    while len(_SCENES) > _SCENES_MAX:
        _SCENES.pop(next(iter(_SCENES)))
    return sd


def scene_fragments(scene_seed: int, walk_seed: int, cfg, cache_root: str | os.PathLike) -> SceneData:
    """The fragments of scene ``scene_seed`` (simulated once, then read from the cache)."""
    from umereg.sim.indoor import fragment_pairs, get_camera, make_scene_fragments

    if not 0 <= int(scene_seed) < 1000:
        raise InputError(f"indoor training scenes must be below 1000 (>= 1000 is the benchmark), got {scene_seed}")
    root = Path(cache_root) / "indoor_scenes"
    root.mkdir(parents=True, exist_ok=True)
    key = scene_key(scene_seed, walk_seed, cfg)
    path = root / f"scene{int(scene_seed):03d}_{key}.npz"
    if path.is_file():
        return _load_scene(path, scene_seed)
    with _scene_lock(root / f".{path.stem}.lock", path) as mine:
        if not mine or path.is_file():
            return _load_scene(path, scene_seed)
        ind = cfg.indoor
        cam = get_camera(ind.camera, **({"stride": ind.camera_stride} if ind.camera_stride else {}))
        t0 = time.perf_counter()
        sf = make_scene_fragments(int(scene_seed), ind.n_fragments, seed=int(walk_seed), n_rooms=ind.n_rooms,
                                  camera=cam, frames_per_fragment=ind.frames_per_fragment,
                                  voxel_size=ind.fragment_voxel, min_views=ind.min_views, fusion=ind.fusion,
                                  step_m=WALK_STEP_M)
        prs = fragment_pairs(sf, 0.0, 1.0)
        pairs = np.array([[p.i, p.j, p.overlap] for p in prs], dtype=np.float64).reshape(-1, 3)
        pts = [f.points for f in sf.fragments]
        off = np.concatenate([[0], np.cumsum([len(p) for p in pts])]).astype(np.int64)
        T_world = np.stack([f.T_world_fragment for f in sf.fragments])
        meta = {"scene_seed": int(scene_seed), "walk_seed": int(walk_seed), **_scene_params(cfg),
                "seconds": round(time.perf_counter() - t0, 2)}
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, points=np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 3), np.float32),
                 offsets=off, T_world=T_world, pairs=pairs, meta=np.array(json.dumps(meta)))
        os.replace(tmp, path)
    return _load_scene(path, scene_seed)


# ---------------------------------------------------------------------------- one pair


def _band_pairs(sd: SceneData, band: str, cfg) -> np.ndarray:
    ind = cfg.indoor
    ov = sd.pairs[:, 2]
    if band == "match":
        return sd.pairs[ov > ind.min_overlap]
    lo, hi = ind.lo_overlap
    return sd.pairs[(ov > lo) & (ov <= hi)]


def select_fragment_pair(spec: IndoorPairSpec, sd: SceneData, cfg) -> tuple[int, int, float, str]:
    """``(i, j, overlap, band)`` of the spec's fragment pair (``i < j``); the band falls back
    to the other one when the scene has no pair in it."""
    if spec.band not in BANDS:
        raise InputError(f"unknown band {spec.band!r}")
    for band in (spec.band, BANDS[1 - BANDS.index(spec.band)]):
        cand = _band_pairs(sd, band, cfg)
        if len(cand):
            perm = np.random.default_rng([spec.scene_seed, spec.walk_seed, BANDS.index(band), 0x9A1]).permutation(
                len(cand))
            i, j, ov = cand[perm[spec.rank % len(cand)]]
            return int(i), int(j), float(ov), band
    raise InputError(f"scene {spec.scene_seed}: no fragment pair with overlap in either band")


def _sem(points: np.ndarray, cfg) -> np.ndarray:
    from umereg.config import SEMConfig
    from umereg.sem import equalize

    return equalize(points, SEMConfig(method=cfg.sem_method, voxel_size=cfg.voxel_size))


def _crop(points: np.ndarray, radius: float) -> np.ndarray:
    if radius <= 0:
        return points
    return points[np.linalg.norm(points, axis=1) <= radius]


def generate_indoor_pair(spec: IndoorPairSpec, cfg, cache_root: str | os.PathLike):
    """Select, rotate, SEM and crop one indoor pair (deterministic in ``spec`` and ``cfg``);
    returns a :class:`umereg.training.data.TrainPair` whose ``meta`` names the fragments."""
    from umereg.training.data import TrainPair

    sd = scene_fragments(spec.scene_seed, spec.walk_seed, cfg, cache_root)
    i, j, ov, band = select_fragment_pair(spec, sd, cfg)
    T = invert_T(sd.T_world[i]) @ sd.T_world[j]  # maps fragment j into fragment i
    src, tgt = sd.points[j], sd.points[i]
    if spec.swap:
        src, tgt, T = tgt, src, invert_T(T)
    s, t, T = rotate_pair(src, tgt, T, quat_matrix(spec.rot_src), quat_matrix(spec.rot_tgt))
    s = _crop(_sem(s, cfg), cfg.crop_radius)
    t = _crop(_sem(t, cfg), cfg.crop_radius)
    src_frag, tgt_frag = (i, j) if spec.swap else (j, i)
    return TrainPair(s, t, T, meta={"scene_seed": spec.scene_seed, "src_fragment": src_frag,
                                    "tgt_fragment": tgt_frag, "overlap": ov, "band": band})


def reaugment_pair(spec: IndoorPairSpec, cached, cfg, rng: np.random.Generator, key: str = ""):
    """Pair ``spec`` (cached as ``cached``) under fresh independent uniform rotations of its
    two fragments (about each fragment's origin).

    ``data.indoor.reaugment_sem`` (default): the rotated raw fragments go through SEM again
    (~0.1 s per cloud; the scene's fragments come from the scene cache), so every epoch
    sees clouds sampled exactly as at inference. Otherwise the cached SEM points are rotated
    and re-snapped to the rho grid (as for LiDAR pairs; cheaper, but re-snapping a rotated
    grid merges ~10-12 % of the points and leaves a hole pattern SEM output never has)."""
    from dataclasses import replace

    from umereg.training.data import TrainPair

    q_s, q_t = random_rotation(rng), random_rotation(rng)
    if cfg.indoor.reaugment_sem:
        p = generate_indoor_pair(replace(spec, rot_src=q_s, rot_tgt=q_t), cfg, cfg.cache_dir)
        p.key = key
        return p
    s, t, T2 = rotate_pair(cached.src, cached.tgt, cached.T, quat_matrix(q_s), quat_matrix(q_t))
    rho = cfg.voxel_size
    s = voxel_downsample(s, rho, snap_to_centre=True)[0]
    t = voxel_downsample(t, rho, snap_to_centre=True)[0]
    return TrainPair(s, t, T2, key)


def shard_of(spec: IndoorPairSpec, cfg, split: str, n_shards: int) -> int:
    """Shard of a spec for ``python -m umereg.training.data CONFIG K/N``: by scene, so that
    no two shards simulate the same scene."""
    scenes = list(cfg.world_seeds if split == "train" else cfg.val_world_seeds)
    return scenes.index(spec.scene_seed) % n_shards
