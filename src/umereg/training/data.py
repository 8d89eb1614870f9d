"""Training pairs for the learned coloring: simulated LiDAR pairs -> SEM points, cached.

A pair is ``(src SEM points (N, 3), tgt SEM points (M, 3), T_target_source)``, each cloud
in its own (yawed) sensor frame, exactly what the coloring network sees at inference:

1. ``umereg.sim.simulate_pair(world_seed, sensor, distance, heading, seed)`` gives two raw
   scans and the GT transform (worlds < 1000 only; >= 1000 is the held-out benchmark);
2. each raw scan is rotated about the sensor's vertical axis by an independent random yaw
   in [-180, 180] deg and the rotations are folded into T: ``T' = R_t T R_s^-1``;
3. SEM (``umereg.sem.equalize``, the range-image method by default: yaw about the sensor
   keeps the sensor at the origin, so it applies unchanged), optionally cropped to a
   horizontal range to bound the network's cost.

Generated pairs are cached as ``.npz`` under ``DataConfig.cache_dir`` (keyed by everything
that determines them), so epochs and reruns reuse them; a background process can fill the
cache while training starts (:class:`PairSource` waits for a pair the worker has not yet
written). After the first epoch a cached pair is re-augmented with a fresh pair of yaws and
re-snapped to the rho grid (cheap; the reference likewise rotates and re-voxelises).

Real KITTI scans (sequence 00, frames 0-5 only) can be mixed in with ``kitti_share``;
frame 15 and every pair using it are never used (they are the real validation pairs).

``data.kind = "indoor"`` replaces the LiDAR simulation by simulated 3DMatch-style fragment
pairs (``umereg.training.indoor_data``: specs, keys, generation and the SO(3)
re-augmentation); :func:`pair_specs`, :func:`spec_key`, :func:`generate_pair`,
:class:`PairSource` and the generator CLI dispatch on it, and the LiDAR code paths (and
their cache keys) are unchanged.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from umereg.errors import InputError
from umereg.geometry import invert_T, make_T, rotation_z, transform_points, voxel_downsample
from umereg.training.config import DataConfig

__all__ = [
    "PairSpec",
    "TrainPair",
    "pair_specs",
    "generate_pair",
    "PairCache",
    "PairSource",
    "kitti_pairs",
    "yaw_pair",
]

DATA_VERSION = 1
KITTI_TRAIN_FRAMES = {0, 1, 2, 3, 4, 5}  # frame 15 is real validation: never trained on


@dataclass(frozen=True)
class PairSpec:
    world_seed: int
    sensor: str
    distance_m: float
    heading_deg: float
    sim_seed: int
    yaw_src: float
    yaw_tgt: float
    # (roll, pitch) of a tilted mount and the horizontal field of view (deg) of each cloud
    tilt_src: tuple[float, float] = (0.0, 0.0)
    tilt_tgt: tuple[float, float] = (0.0, 0.0)
    fov_src: tuple[float, float] = (360.0, 0.0)  # (width, centre azimuth)
    fov_tgt: tuple[float, float] = (360.0, 0.0)

    def key_dict(self) -> dict:
        """The fields that determine the pair; defaults of the later fields are left out so
        caches of specs made before them keep their keys."""
        d = asdict(self)
        for name in ("tilt_src", "tilt_tgt"):
            if tuple(d[name]) == (0.0, 0.0):
                d.pop(name)
        for name in ("fov_src", "fov_tgt"):
            if d[name][0] >= 360.0:
                d.pop(name)
        return d


@dataclass
class TrainPair:
    src: np.ndarray  # (N, 3) float64 SEM points, source sensor frame (yawed)
    tgt: np.ndarray  # (M, 3) float64
    T: np.ndarray  # (4, 4) float64 T_target_source
    key: str = ""
    meta: dict = field(default_factory=dict)  # extra facts stored with the cached pair (indoor: the fragments)


def pair_specs(cfg: DataConfig, split: str, n: int, seed: int) -> list[PairSpec]:
    """``n`` deterministic pair specifications for ``split`` ("train" or "val")
    (:class:`PairSpec`; indoor configs: ``umereg.training.indoor_data.IndoorPairSpec``)."""
    if getattr(cfg, "kind", "lidar") == "indoor":
        from umereg.training.indoor_data import indoor_pair_specs

        return indoor_pair_specs(cfg, split, n, seed)
    if split not in ("train", "val"):
        raise InputError(f"split must be 'train' or 'val', got {split!r}")
    worlds = cfg.world_seeds if split == "train" else cfg.val_world_seeds
    if n > 0 and not worlds:
        raise InputError(f"no world seeds for split {split!r}")
    rng = np.random.default_rng([int(seed), 0 if split == "train" else 1, 0x7A11])
    extra = np.random.default_rng([int(seed), 0 if split == "train" else 1, 0x7117])
    lo, hi = cfg.distance_m
    out = []
    for i in range(n):
        w = int(worlds[i % len(worlds)]) if i < len(worlds) else int(rng.choice(worlds))
        sensor = str(cfg.sensors[int(rng.integers(len(cfg.sensors)))])
        if rng.random() < cfg.far_share:
            d = float(rng.uniform(0.5, lo)) if (rng.random() < 0.5 and lo > 0.5) else float(rng.uniform(hi, cfg.max_distance_m))
        else:
            d = float(rng.uniform(lo, hi))
        heading = float(cfg.heading_deg[int(rng.integers(len(cfg.heading_deg)))]) if cfg.heading_deg else 0.0
        yaw_s, yaw_t = (float(v) for v in rng.uniform(-cfg.yaw_deg, cfg.yaw_deg, 2))
        spec = PairSpec(w, sensor, round(d, 3), heading, int(rng.integers(1 << 30)), round(yaw_s, 4), round(yaw_t, 4))
        out.append(_with_mount_and_fov(spec, cfg, extra))
    return out


def _with_mount_and_fov(spec: PairSpec, cfg: DataConfig, rng: np.random.Generator) -> PairSpec:
    """Draw tilt and field of view per cloud from their own stream (so the base draws,
    and the pairs of configs without them, stay as they were)."""
    u = rng.random(4)
    tilt = rng.uniform(-cfg.tilt_max_deg, cfg.tilt_max_deg, (2, 2))
    fov = rng.uniform(cfg.fov_deg[0], cfg.fov_deg[1], 2)
    centre = rng.uniform(-180.0, 180.0, 2)
    kw = {}
    for c, name in enumerate(("src", "tgt")):
        if u[c] < cfg.tilt_share:
            kw[f"tilt_{name}"] = (round(float(tilt[c, 0]), 3), round(float(tilt[c, 1]), 3))
        if u[2 + c] < cfg.fov_share and fov[c] < 360.0:
            kw[f"fov_{name}"] = (round(float(fov[c]), 2), round(float(centre[c]), 2))
    return replace(spec, **kw) if kw else spec


def _sem(points: np.ndarray, cfg: DataConfig) -> np.ndarray:
    from umereg.config import SEMConfig
    from umereg.sem import equalize

    method = cfg.sem_method
    return equalize(points[:, :3], SEMConfig(method=method, voxel_size=cfg.voxel_size))


def _crop(points: np.ndarray, radius: float) -> np.ndarray:
    if radius <= 0:
        return points
    return points[np.hypot(points[:, 0], points[:, 1]) <= radius]


def yaw_pair(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, yaw_src: float, yaw_tgt: float):
    """Rotate ``src`` by ``yaw_src`` and ``tgt`` by ``yaw_tgt`` (deg, about z through the
    sensor) and fold the rotations into ``T``: returns ``(src', tgt', T')``."""
    R_s = make_T(rotation_z(yaw_src), np.zeros(3))
    R_t = make_T(rotation_z(yaw_tgt), np.zeros(3))
    return transform_points(R_s, src), transform_points(R_t, tgt), R_t @ T @ invert_T(R_s)


def generate_pair(spec: PairSpec, cfg: DataConfig) -> TrainPair:
    """Simulate, yaw, SEM and crop one pair (deterministic in ``spec`` and ``cfg``)."""
    if cfg.kind == "indoor":
        from umereg.training.indoor_data import generate_indoor_pair

        return generate_indoor_pair(spec, cfg, cfg.cache_dir)
    from umereg.sim import simulate_pair

    from umereg.sim import limit_fov

    s, t, T = simulate_pair(world_seed=spec.world_seed, sensor=spec.sensor, distance_m=spec.distance_m,
                            yaw_deg=spec.heading_deg, seed=spec.sim_seed,
                            source_tilt_deg=tuple(spec.tilt_src), target_tilt_deg=tuple(spec.tilt_tgt))
    # the field of view is cut in the sensor frame, before the training yaw
    s = limit_fov(s, *spec.fov_src)
    t = limit_fov(t, *spec.fov_tgt)
    s3, t3, T = yaw_pair(s[:, :3].astype(np.float64), t[:, :3].astype(np.float64), T, spec.yaw_src, spec.yaw_tgt)
    src = _crop(_sem(s3, cfg), cfg.crop_radius)
    tgt = _crop(_sem(t3, cfg), cfg.crop_radius)
    return TrainPair(src, tgt, T)


def _cfg_fingerprint(cfg: DataConfig) -> dict:
    return {"v": DATA_VERSION, "sem": cfg.sem_method, "rho": cfg.voxel_size, "crop": cfg.crop_radius}


def spec_key(spec: PairSpec, cfg: DataConfig) -> str:
    if cfg.kind == "indoor":
        from umereg.training.indoor_data import indoor_spec_key

        return indoor_spec_key(spec, cfg)
    blob = json.dumps({"spec": spec.key_dict(), **_cfg_fingerprint(cfg)}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


class PairCache:
    """``.npz`` files ``<cache_dir>/<key>.npz`` holding src, tgt (float32), T (float64)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.root / f"{key}.npz"

    def has(self, key: str) -> bool:
        return self.path(key).is_file()

    def save(self, key: str, pair: TrainPair, meta: dict | None = None) -> None:
        p = self.path(key)
        tmp = p.with_name(f".{p.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, src=pair.src.astype(np.float32), tgt=pair.tgt.astype(np.float32), T=pair.T.astype(np.float64),
                 meta=np.array(json.dumps(meta or {})))
        os.replace(tmp, p)

    def load(self, key: str) -> TrainPair:
        with np.load(self.path(key)) as z:
            # SEM points are voxel centres: float32 storage keeps them to ~1e-6 m
            return TrainPair(z["src"].astype(np.float64), z["tgt"].astype(np.float64), z["T"].astype(np.float64), key)


def spec_from_dict(d: dict, cfg: DataConfig):
    """The spec of ``asdict(spec)`` (background worker, cache meta) for ``cfg``'s data kind."""
    if cfg.kind == "indoor":
        from umereg.training.indoor_data import IndoorPairSpec

        return IndoorPairSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
    return PairSpec(**d)


def world_grouped(order: list[int], specs: list, lookahead: int = 480) -> list[int]:
    """``order`` rearranged for generation: walking it, the first pair of a world pulls in
    the other pairs of that world among the next ``lookahead`` entries, so the world (1.8 s
    of a 2.5 s LiDAR pair here) is built once for all of them (``cached_world`` keeps only
    the latest two). Every index stays, none moves later than ``lookahead`` places' worth of
    pairs of its own world; specs without a ``world_seed`` (indoor) keep ``order``."""
    if lookahead < 1:
        raise InputError(f"lookahead must be >= 1, got {lookahead}")
    if not order or not hasattr(specs[order[0]], "world_seed"):
        return list(order)
    at: dict[int, list[int]] = {}  # world -> its positions in order, ascending
    for pos, i in enumerate(order):
        at.setdefault(int(specs[i].world_seed), []).append(pos)
    done = np.zeros(len(order), dtype=bool)
    out: list[int] = []
    for a, i in enumerate(order):
        if done[a]:
            continue
        positions = at[int(specs[i].world_seed)]
        for b in positions[bisect.bisect_left(positions, a):bisect.bisect_left(positions, a + lookahead)]:
            if not done[b]:
                done[b] = True
                out.append(order[b])
    return out


def _generate_worker(specs: list[dict], cfg_json: str, root: str) -> None:  # pragma: no cover - subprocess
    import torch

    torch.set_num_threads(1)
    cfg = DataConfig.model_validate_json(cfg_json)
    cache = PairCache(root)
    for d in specs:
        spec = spec_from_dict(d, cfg)
        key = spec_key(spec, cfg)
        if cache.has(key):
            continue
        try:
            pair = generate_pair(spec, cfg)
        except Exception as exc:  # noqa: BLE001 - record and go on; the trainer skips it
            (cache.root / f"{key}.failed").write_text(f"{type(exc).__name__}: {exc}\n")
            continue
        cache.save(key, pair, {"spec": asdict(spec), **pair.meta})


def kitti_pairs(root: str | os.PathLike) -> list[tuple[str, str, str, np.ndarray]]:
    """Real KITTI training pairs from ``root/pairs.txt``: both frames in 0-5 (sequence 00);
    any pair using another frame (frame 15: the real validation) is left out."""
    from umereg.datasets.kitti import read_pairs_table

    f = Path(root) / "pairs.txt"
    if not f.is_file():
        raise InputError(f"{f} does not exist (data.kitti_root)")
    return [(seq, a, b, T) for seq, a, b, T in read_pairs_table(f)
            if seq == "00" and int(a) in KITTI_TRAIN_FRAMES and int(b) in KITTI_TRAIN_FRAMES]


class PairSource:
    """Deterministic stream of training pairs (step -> pair) backed by :class:`PairCache`.

    Step ``s`` of epoch ``e = s // n`` uses pair ``order_e[s % n]`` (``order_0`` is the
    generation order, later epochs a seeded permutation), so a resumed run sees exactly
    the pairs an uninterrupted one would, whatever the background worker's pace.
    """

    def __init__(self, cfg: DataConfig, seed: int, split: str = "train", n: int | None = None,
                 background: bool | None = None, log=None, start_step: int = 0):
        self.cfg = cfg
        self.seed = int(seed)
        self.split = split
        n = (cfg.n_pairs if split == "train" else cfg.n_val_pairs) if n is None else n
        self.specs = pair_specs(cfg, split, n, seed)
        self.keys = [spec_key(s, cfg) for s in self.specs]
        self.cache = PairCache(cfg.cache_dir)
        self.log = log or (lambda msg: None)
        self._proc = None
        bg = cfg.generate_in_background if background is None else background
        # the background worker makes the missing pairs in the order the run needs them from
        # start_step on (a run resumed on a fresh machine would otherwise wait for most of the cache)
        # (grouped by world within a window: the world is most of a pair's cost)
        missing = [asdict(self.specs[i]) for i in world_grouped(self.need_order(start_step), self.specs)
                   if not self.cache.has(self.keys[i])]
        if bg and missing:
            ctx = mp.get_context("spawn")
            self._proc = ctx.Process(target=_generate_worker, args=(missing, cfg.model_dump_json(), str(self.cache.root)),
                                     daemon=True)
            self._proc.start()
            self.log(f"generating {len(missing)} {split} pairs in the background (pid {self._proc.pid})")
        self._kitti = None
        if split == "train" and cfg.kitti_share > 0:
            self._kitti = kitti_pairs(cfg.kitti_root)
            if not self._kitti:
                raise InputError(f"no usable KITTI training pairs (frames 0-5) under {cfg.kitti_root}")
            self._kitti_scans: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.specs)

    def close(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5)
        self._proc = None

    def shard(self, k: int, n_shards: int) -> list[int]:
        """The base-list indices of shard ``k`` of ``n_shards`` (the generator CLI): every
        ``n_shards``-th pair, or for indoor data every ``n_shards``-th scene's pairs (so no
        two shards simulate the same scene)."""
        if self.cfg.kind == "indoor":
            from umereg.training.indoor_data import shard_of

            return [i for i, s in enumerate(self.specs) if shard_of(s, self.cfg, self.split, n_shards) == k]
        return list(range(k, len(self.specs), n_shards))

    def n_cached(self) -> int:
        return sum(self.cache.has(k) for k in self.keys)

    def _failed(self, key: str) -> bool:
        return (self.cache.root / f"{key}.failed").is_file()

    def pair(self, i: int, timeout: float = 3600.0) -> TrainPair | None:
        """Pair ``i`` of the base list (generated here if no worker is producing it);
        None when its generation failed."""
        key = self.keys[i]
        t0 = time.time()
        while not self.cache.has(key):
            if self._failed(key):
                return None
            if self._proc is None or not self._proc.is_alive():
                try:
                    p = generate_pair(self.specs[i], self.cfg)
                except Exception as exc:  # noqa: BLE001
                    (self.cache.root / f"{key}.failed").write_text(f"{type(exc).__name__}: {exc}\n")
                    self.log(f"pair {i} ({self.specs[i]}) failed: {exc}")
                    return None
                self.cache.save(key, p, {"spec": asdict(self.specs[i]), **p.meta})
                break
            if time.time() - t0 > timeout:
                raise TimeoutError(f"pair {i} not generated after {timeout:.0f} s")
            time.sleep(0.5)
        return self.cache.load(key)

    def order(self, epoch: int) -> np.ndarray:
        n = len(self.specs)
        if epoch == 0:
            return np.arange(n)
        return np.random.default_rng([self.seed, int(epoch), 0x0DE7]).permutation(n)

    def need_order(self, start_step: int = 0) -> list[int]:
        """Every base-list index once, in the order steps ``start_step, start_step + 1, ...``
        first use them (the rest of this epoch, then the next epoch's order); validation
        sources and ``start_step = 0`` give the generation order."""
        n = len(self.specs)
        if self.split != "train" or start_step <= 0 or n == 0:
            return list(range(n))
        epoch, j = divmod(int(start_step), n)
        seen = np.zeros(n, dtype=bool)
        out: list[int] = []
        for i in np.concatenate([self.order(epoch)[j:], self.order(epoch + 1)]):
            if not seen[i]:
                seen[i] = True
                out.append(int(i))
        return out

    def _kitti_pair(self, step: int) -> TrainPair:
        from umereg.io import read_points

        rng = np.random.default_rng([self.seed, int(step), 0x4B17])
        seq, a, b, T = self._kitti[int(rng.integers(len(self._kitti)))]
        if rng.random() < 0.5:  # either direction
            a, b, T = b, a, invert_T(T)
        clouds = []
        for f in (a, b):
            if f not in self._kitti_scans:
                raw = read_points(Path(self.cfg.kitti_root) / f"sequences/{seq}/velodyne/{f}.bin")
                self._kitti_scans[f] = np.asarray(raw, dtype=np.float64)[:, :3]
            clouds.append(self._kitti_scans[f])
        ys, yt = rng.uniform(-self.cfg.yaw_deg, self.cfg.yaw_deg, 2)
        s, t, T2 = yaw_pair(clouds[0], clouds[1], T, float(ys), float(yt))
        return TrainPair(_crop(_sem(s, self.cfg), self.cfg.crop_radius), _crop(_sem(t, self.cfg), self.cfg.crop_radius),
                         T2, f"kitti:{seq}:{a}->{b}")

    def for_step(self, step: int) -> TrainPair | None:
        """The pair of training step ``step`` (augmented after the first epoch)."""
        if self._kitti is not None:
            r = np.random.default_rng([self.seed, int(step), 0x5EA1]).random()
            if r < self.cfg.kitti_share:
                return self._kitti_pair(step)
        n = len(self.specs)
        epoch, j = divmod(int(step), n)
        i = int(self.order(epoch)[j])
        p = self.pair(i)
        if p is None or epoch == 0 or not self.cfg.reaugment:
            return p
        rng = np.random.default_rng([self.seed, int(step), 0xA06])
        if self.cfg.kind == "indoor":
            if self.cfg.indoor.rotation == "none":
                return p
            from umereg.training.indoor_data import reaugment_pair

            return reaugment_pair(self.specs[i], p, self.cfg, rng, p.key + f"@e{epoch}")
        ys, yt = rng.uniform(-self.cfg.yaw_deg, self.cfg.yaw_deg, 2)
        s, t, T = yaw_pair(p.src, p.tgt, p.T, float(ys), float(yt))
        rho = self.cfg.voxel_size
        s = voxel_downsample(s, rho, snap_to_centre=True)[0]
        t = voxel_downsample(t, rho, snap_to_centre=True)[0]
        return TrainPair(s, t, T, p.key + f"@e{epoch}")

    def all_pairs(self) -> list[TrainPair]:
        """Every pair of the base list (validation), skipping failed ones."""
        out = []
        for i in range(len(self.specs)):
            p = self.pair(i)
            if p is not None:
                out.append(p)
        return out


GENERATE_USAGE = "usage: python -m umereg.training.data CONFIG [K/N] [--from-step S]"


def generate_cli(argv: list[str] | None = None) -> None:  # pragma: no cover - helper entry point
    """``python -m umereg.training.data CONFIG [K/N] [--from-step S]``: fill the cache (val,
    then train) in this process; with ``K/N`` only the pairs i with i % N == K (run N of
    these at once; indoor configs: the pairs of every N-th scene, see :meth:`PairSource.shard`);
    with ``--from-step S`` the train pairs in the order a run resumed at step S needs them
    (:meth:`PairSource.need_order`; the step of ``training/<run>/state.pt``), so that the
    trainer on a fresh machine rarely waits."""
    import sys

    from umereg.training.config import load_train_config

    args = list(sys.argv[1:] if argv is None else argv)
    from_step = 0
    if "--from-step" in args:
        at = args.index("--from-step")
        try:
            from_step = int(args[at + 1])
        except (IndexError, ValueError):
            raise SystemExit(GENERATE_USAGE) from None
        if from_step < 0:
            raise SystemExit(f"--from-step needs a step >= 0, got {from_step}")
        del args[at:at + 2]
    if not args:
        raise SystemExit(GENERATE_USAGE)
    cfg = load_train_config(args[0])
    k, n_shards = (int(v) for v in args[1].split("/")) if len(args) > 1 else (0, 1)
    if not 0 <= k < n_shards:
        raise SystemExit(f"shard K/N needs 0 <= K < N, got {k}/{n_shards}")
    for split, n in (("val", cfg.data.n_val_pairs), ("train", cfg.data.n_pairs)):
        src = PairSource(cfg.data, cfg.seed, split, n, background=False, log=print)
        mine = set(src.shard(k, n_shards))
        for i in (j for j in world_grouped(src.need_order(from_step), src.specs) if j in mine):
            t0 = time.time()
            p = src.pair(i)
            if p is not None:
                print(f"{split} {i}: {len(p.src)} / {len(p.tgt)} points, {time.time() - t0:.1f} s", flush=True)


if __name__ == "__main__":  # pragma: no cover
    generate_cli()
