"""The fixed synthetic benchmark (``synthetic_v1``): held-out worlds and sensors.

Composition (``SPEC_V1``): a few simulated sequences in worlds with seeds >= 1000 (training
uses world seeds < 1000) scanned by sensors no training run uses (``HELD_OUT_SENSORS``:
specifications defined only here), written in the KITTI odometry layout, and problem
lists built from them with the KITTI / RotKITTI / LoKITTI protocols of
``umereg.benchmarks.builders`` (fewer problems per bin than the paper: see the manifest's
``composition``). Rotation bins that the trajectories cannot fill with real pose pairs are
filled by rotating the source about its sensor's z axis (``augmented`` pairs; see
``builders``).

It is built on first use and cached under ``$UMEREG_CACHE/synthetic_v1`` (default
``~/.cache/umereg/synthetic_v1``). The build is deterministic: the one command

    umereg make-benchmark --dataset synthetic [--root DIR] [--rebuild]

regenerates it bit-identically for the same simulator (``manifest.json`` records the
simulator's version and source sha256, the sha256 of every list and a digest of every
scan, so two builds can be compared; a cache built by another simulator source gives a
warning when used).

A second, harder benchmark (``synthetic_hard_v1``, ``SPEC_HARD_V1``, cached under
``$UMEREG_CACHE/synthetic_hard_v1``) holds four lists on held-out worlds 1003-1006:
``tilted`` (RotKITTI-style pairs whose source is ray-cast from a sensor on a mount tilted
5-20 deg), ``fov`` (KITTI-style pairs whose source keeps a 120-180 deg horizontal field of
view), ``beams32`` (RotnuScenes-like rotated pairs <= 30 m apart, held-out 32-beam sensor)
and ``beams16`` (nuScenes-like pairs <= 30 m apart, held-out 16-beam sensor). The tilted
and FOV-limited source scans are written as their own files under ``sources/``, so the
lists are ordinary JSONL / text pair lists. Built on first use, or with

    umereg make-benchmark --dataset synthetic --kinds tilted,fov,beams32,beams16 [--rebuild]
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from umereg.benchmarks.builders import BUILDER_VERSION, make_benchmarks
from umereg.datasets import KittiOdometry, PairList, load_jsonl
from umereg.errors import InputError

SYNTHETIC_VERSION = "synthetic_v1"
LIST_NAMES = ("kitti", "rotkitti", "lokitti", "consecutive")


def default_cache_dir(version: str = SYNTHETIC_VERSION) -> Path:
    base = os.environ.get("UMEREG_CACHE")
    return (Path(base).expanduser() if base else Path.home() / ".cache" / "umereg") / version


def held_out_sensors() -> dict[str, Any]:
    """Sensor specifications used only by this benchmark (never by training)."""
    from umereg.sim.sensors import SensorSpec

    return {
        # 40 beams, non-uniform (dense near the horizon), like a Hesai Pandar40
        "bench40": SensorSpec(
            name="bench40",
            elevations_deg=np.concatenate([np.linspace(7.0, 2.0, 6), np.linspace(1.67, -6.0, 24), np.linspace(-7.0, -16.0, 10)]),
            azimuth_steps=1800, max_range=150.0, min_range=1.0, mount_height=1.90, range_sigma=0.02,
            rate_hz=10.0, detect_range=120.0, description="held-out 40-beam sensor (Pandar40-like), benchmark only",
        ),
        # 64 beams, uniform +-16.6 deg, like an Ouster OS1-64
        "bench64u": SensorSpec(
            name="bench64u",
            elevations_deg=np.linspace(16.6, -16.6, 64), azimuth_steps=1024, max_range=120.0, min_range=0.8,
            mount_height=1.75, range_sigma=0.03, rate_hz=10.0, detect_range=100.0,
            description="held-out uniform 64-beam sensor (OS1-64-like), benchmark only",
        ),
    }


@dataclass(frozen=True)
class SynthSequence:
    sequence: str
    world_seed: int
    sensor: str
    frames: int
    seed: int


SPEC_V1: dict[str, Any] = {
    "version": SYNTHETIC_VERSION,
    "sequences": [
        SynthSequence("00", 1000, "bench40", 200, 1000),
        SynthSequence("01", 1001, "bench64u", 200, 1001),
        SynthSequence("02", 1002, "bench40", 200, 1002),
    ],
    "seed": 0,
    "rot_counts": (40, 20, 20, 20, 20),
    "augment_rotation": True,
    "lo_count": 60,
    "consecutive_n": 30,
    "consecutive_step": 5,
}


def _simulate(out_dir: Path, seq: SynthSequence, sensors: dict[str, Any] | None = None, **extra: Any) -> None:
    try:
        from umereg import sim
    except ImportError as exc:  # pragma: no cover
        raise InputError(f"the synthetic benchmark needs umereg.sim ({exc})") from None
    if not hasattr(sim, "simulate_sequence"):
        raise InputError("umereg.sim.simulate_sequence is not available in this install")
    sensors = held_out_sensors() if sensors is None else sensors
    sensor = sensors.get(seq.sensor, seq.sensor)
    kw = dict(frames=seq.frames, sensor=sensor, world_seed=seq.world_seed, seed=seq.seed, sequence=seq.sequence, **extra)
    params = inspect.signature(sim.simulate_sequence).parameters
    kw = {k: v for k, v in kw.items() if k in params or any(p.kind == p.VAR_KEYWORD for p in params.values())}
    sim.simulate_sequence(out_dir, **kw)


def simulator_fingerprint() -> dict[str, str]:
    """The simulator's version and a sha256 of its source (scans are bit-identical only for the same)."""
    import umereg.sim as sim

    h = hashlib.sha256()
    for p in sorted(Path(sim.__file__).parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return {"generator_version": str(getattr(sim, "GENERATOR_VERSION", "?")), "source_sha256": h.hexdigest()}


def _digest_scans(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted((root / "sequences").rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(hashlib.sha256(p.read_bytes()).digest())
    for p in sorted((root / "poses").glob("*.txt")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def _spec_json(spec: dict[str, Any]) -> dict[str, Any]:
    out = dict(spec)
    out["sequences"] = [asdict(s) for s in spec["sequences"]]
    out["rot_counts"] = list(spec["rot_counts"])
    return out


def build_synthetic(root: str | Path, spec: dict[str, Any] | None = None, console: Any = None) -> Path:
    """Simulate the sequences and build the lists into ``root`` (which must not exist)."""
    spec = spec or SPEC_V1
    if spec.get("kind") == "hard":
        return build_synthetic_hard(root, spec, console)
    root = Path(root)
    if root.exists():
        raise InputError(f"{root} exists; remove it or pass --rebuild")
    t0 = time.perf_counter()
    simulator = simulator_fingerprint()  # before simulating: the source the scans come from
    tmp = root.with_name(f".{root.name}.partial-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        for seq in spec["sequences"]:
            if console is not None:
                console.print(f"simulating sequence {seq.sequence}: world {seq.world_seed}, {seq.sensor}, {seq.frames} frames",
                              highlight=False)
            _simulate(tmp, seq)
        odo = KittiOdometry(tmp, name=spec["version"])
        sensors = {name: {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in asdict(s).items()}
                   for name, s in held_out_sensors().items()}
        extra = {"synthetic": {"spec": _spec_json(spec), "sensors": sensors}}
        if console is not None:
            console.print("building the problem lists", highlight=False)
        paths = make_benchmarks(
            odo, tmp / "benchmarks", kinds=LIST_NAMES, seed=spec["seed"], augment_rotation=spec["augment_rotation"],
            rot_counts=spec["rot_counts"], lo_count=spec["lo_count"], consecutive_n=spec["consecutive_n"],
            consecutive_step=spec["consecutive_step"], extra_manifest=extra, root_label=spec["version"],
        )
        lists, comp = {}, {}
        for kind, p in paths.items():
            man = json.loads(p.with_name(f"{kind}.manifest.json").read_text())
            lists[kind] = {"file": f"benchmarks/{p.name}", "n_pairs": man["n_pairs"], "sha256": man["sha256"]["jsonl"],
                           "n_augmented": man["n_augmented"]}
            comp[kind] = man.get("composition")
        manifest = {
            "generator": "umereg.benchmarks.synthetic",
            "version": spec["version"],
            "builder_version": BUILDER_VERSION,
            "regenerate": "umereg make-benchmark --dataset synthetic --rebuild",
            "spec": _spec_json(spec),
            "simulator": simulator,
            "lists": lists,
            "composition": comp,
            "scans_sha256": _digest_scans(tmp),
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        (tmp / "build_time_s.txt").write_text(f"{time.perf_counter() - t0:.1f}\n")  # informative, not hashed
        try:
            os.replace(tmp, root)
        except OSError:
            if not (root / "manifest.json").is_file():  # another process finished first otherwise
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root


def ensure_synthetic_benchmark(
    root: str | Path | None = None, rebuild: bool = False, console: Any = None, spec: dict[str, Any] | None = None
) -> Path:
    """The synthetic benchmark's folder, built on first use (or again with ``rebuild``)."""
    root = Path(root).expanduser() if root is not None else default_cache_dir((spec or SPEC_V1)["version"])
    man = root / "manifest.json"
    if root.exists() and rebuild:
        if not man.is_file() or json.loads(man.read_text()).get("generator") != "umereg.benchmarks.synthetic":
            raise InputError(f"{root} is not a synthetic benchmark folder; refusing to delete it")
        shutil.rmtree(root)
    if man.is_file():
        _warn_if_stale(json.loads(man.read_text()), console)
        return root
    if root.exists() and any(root.iterdir()):
        raise InputError(f"{root} exists but holds no finished synthetic benchmark; remove it or choose another --root")
    if root.exists():
        root.rmdir()
    root.parent.mkdir(parents=True, exist_ok=True)
    return build_synthetic(root, spec, console)


def _warn_if_stale(manifest: dict[str, Any], console: Any) -> None:
    built = manifest.get("simulator") or {}
    now = simulator_fingerprint()
    if built.get("source_sha256") != now["source_sha256"] and console is not None:
        console.print(
            f"[yellow]warning:[/] the cached synthetic benchmark was built with another simulator "
            f"(version {built.get('generator_version', '?')}, source {str(built.get('source_sha256', '?'))[:12]}; "
            f"now {now['generator_version']}, {now['source_sha256'][:12]}): rebuilding would give other scans. "
            "Results stay comparable only between runs on the same build (see its manifest.json).",
            highlight=False, soft_wrap=True,
        )


def open_synthetic(name: str, root: str | Path | None = None) -> PairList:
    """One list of the synthetic benchmark (``kitti``, ``rotkitti``, ``lokitti``, ``consecutive``)
    or of the hard one (``tilted``, ``fov``, ``beams32``, ``beams16``; ``root`` is then that
    benchmark's folder, default ``$UMEREG_CACHE/synthetic_hard_v1``)."""
    if name in HARD_LIST_NAMES:
        return _open_hard(name, root)
    if name not in LIST_NAMES:
        raise InputError(f"synthetic benchmark lists: {', '.join(LIST_NAMES + HARD_LIST_NAMES)} (got {name!r})")
    from rich.console import Console

    path = ensure_synthetic_benchmark(root, console=Console(stderr=True))
    pl = load_jsonl(path / "benchmarks" / f"{name}.jsonl", base=path, name=f"{SYNTHETIC_VERSION}:{name}")
    pl.info.update(root=str(path))
    return pl


# =========================================================================== synthetic_hard_v1
#
# Hard cases on held-out worlds (1003-1006; v1 uses 1000-1002, training < 1000): tilted
# mounts, a limited horizontal field of view, and 32- / 16-beam sensors whose specs no
# training run uses. See docs/benchmarks.md ("The hard synthetic lists").

HARD_VERSION = "synthetic_hard_v1"
HARD_LIST_NAMES = ("tilted", "fov", "beams32", "beams16")
SOURCES_DIR = "sources"  # the lists' own source scans (tilted / FOV-limited), per list


def held_out_sensors_hard() -> dict[str, Any]:
    """The 32- and 16-beam sensors of ``synthetic_hard_v1`` (never used by training: other
    elevation tables, azimuth steps and mount heights than ``sim.sensors``' hdl32 / vlp16)."""
    from umereg.sim.sensors import SensorSpec

    return {
        # 32 beams, non-uniform +15 .. -25 deg, dense around the horizon (RS-32-like)
        "bench32": SensorSpec(
            name="bench32",
            elevations_deg=np.concatenate([[15.0, 11.0, 8.0, 5.5, 3.5], np.linspace(2.0, -7.0, 19),
                                           [-8.5, -10.0, -11.5, -13.5, -15.5, -18.0, -21.0, -25.0]]),
            azimuth_steps=1000, max_range=100.0, min_range=0.8, mount_height=2.00, range_sigma=0.03,
            rate_hz=20.0, detect_range=80.0, description="held-out 32-beam sensor (RS-32-like), benchmark only",
        ),
        # 16 beams, uniform +10 .. -20 deg (2 deg), mounted low
        "bench16": SensorSpec(
            name="bench16",
            elevations_deg=np.linspace(10.0, -20.0, 16), azimuth_steps=1500, max_range=100.0, min_range=0.8,
            mount_height=1.55, range_sigma=0.02, rate_hz=10.0, detect_range=75.0,
            description="held-out 16-beam sensor (+10..-20 deg, 1.55 m mount), benchmark only",
        ),
    }


_KITTI_BANDS = [[5.0, 10.0], [10.0, 20.0], [20.0, 30.0], [30.0, 40.0], [40.0, 50.0]]
_NU_BANDS = [[5.0, 10.0], [10.0, 20.0], [20.0, 30.0]]

SPEC_HARD_V1: dict[str, Any] = {
    "version": HARD_VERSION,
    "kind": "hard",
    "sequences": [
        SynthSequence("03", 1003, "bench40", 200, 1003),
        SynthSequence("04", 1004, "bench64u", 200, 1004),
        SynthSequence("05", 1005, "bench32", 200, 1005),
        SynthSequence("06", 1006, "bench16", 320, 1006),
    ],
    "seed": 0,
    "lists": {
        # RotKITTI-style, source ray-cast from a mount tilted 5-20 deg (total tilt of its z axis)
        "tilted": {"protocol": "rotkitti", "sequences": ["03", "04"], "counts": [16, 8, 8, 8, 8],
                   "max_distance": 50.0, "augment": True, "tilt_deg": [5.0, 20.0]},
        # KITTI-style, source cut to a 120-180 deg horizontal FOV around a random azimuth
        "fov": {"protocol": "kitti", "sequences": ["03", "04"], "bands": _KITTI_BANDS, "n": 50,
                "fov_deg": [120.0, 180.0]},
        # RotnuScenes-like: real rotated pairs <= 30 m apart, held-out 32-beam sensor
        "beams32": {"protocol": "rotkitti", "sequences": ["05"], "counts": [16, 8, 8, 8, 8],
                    "max_distance": 30.0, "augment": True},
        # nuScenes-like: KITTI-style chains <= 30 m apart, held-out 16-beam sensor
        "beams16": {"protocol": "kitti", "sequences": ["06"], "bands": _NU_BANDS, "n": 50},
    },
}


def spec_for_lists(names: Any) -> dict[str, Any] | None:
    """The spec that holds the lists ``names`` (``SPEC_HARD_V1`` for the hard ones, else None = v1)."""
    names = [str(n) for n in (names or [])]
    hard = [n for n in names if n in HARD_LIST_NAMES or n == HARD_VERSION]
    if not hard:
        return None
    if len(hard) != len(names):
        raise InputError(f"the lists {', '.join(HARD_LIST_NAMES)} form their own benchmark ({HARD_VERSION}); "
                         "build it without the synthetic_v1 lists")
    return SPEC_HARD_V1


def _hard_spec_json(spec: dict[str, Any]) -> dict[str, Any]:
    out = dict(spec)
    out["sequences"] = [asdict(s) for s in spec["sequences"]]
    return json.loads(json.dumps(out))


def _sensor_json(specs: dict[str, Any]) -> dict[str, Any]:
    return {name: {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in asdict(s).items()}
            for name, s in specs.items()}


def _digest_dir(root: Path, sub: str) -> str:
    h = hashlib.sha256()
    for p in sorted((root / sub).rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def _sub_seed(seed: int, name: str) -> int:
    """A stable per-list seed (independent of the list order in the spec)."""
    return int(np.random.default_rng([int(seed), HARD_LIST_NAMES.index(name)]).integers(2**31))


def tilt_roll_pitch(tilt_deg: np.ndarray, azimuth_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(roll, pitch) in degrees of ``sim.mount_tilt_T`` whose z axis leans ``tilt_deg`` from
    the vehicle's up axis, towards azimuth ``azimuth_deg`` (mixes roll and pitch):
    the z axis of Ry(pitch) Rx(roll) makes arccos(cos roll cos pitch) with the vertical."""
    tilt = np.radians(np.asarray(tilt_deg, dtype=np.float64))
    az = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
    roll = tilt * np.cos(az)
    pitch = np.sign(np.sin(az)) * np.arccos(np.clip(np.cos(tilt) / np.cos(roll), -1.0, 1.0))
    return np.degrees(roll), np.degrees(pitch)


def _mount_rotations(roll_deg: np.ndarray, pitch_deg: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations Ry(pitch) @ Rx(roll), as ``sim.mount_tilt_T``."""
    r, p = np.radians(roll_deg), np.radians(pitch_deg)
    n = len(r)
    Rx = np.zeros((n, 3, 3))
    Rx[:, 0, 0] = 1
    Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = np.cos(r), -np.sin(r), np.sin(r), np.cos(r)
    Ry = np.zeros((n, 3, 3))
    Ry[:, 1, 1] = 1
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 2, 0], Ry[:, 2, 2] = np.cos(p), np.sin(p), -np.sin(p), np.cos(p)
    return Ry @ Rx


def _subsample_bands(pairs: list, n: int | None, rng: np.random.Generator) -> list:
    """At most ``n`` pairs, drawn per distance band in proportion to its size (largest
    remainder), keeping the list order."""
    if n is None or len(pairs) <= n:
        return pairs
    bands: dict[str, list[int]] = {}
    for k, p in enumerate(pairs):
        bands.setdefault(p.metadata.get("distance_band", ""), []).append(k)
    sizes = np.array([len(v) for v in bands.values()], dtype=float)
    quota = n * sizes / sizes.sum()
    take = np.floor(quota).astype(int)
    for b in np.argsort(-(quota - take), kind="stable")[: n - int(take.sum())]:
        take[b] += 1
    keep: list[int] = []
    for (label, idx), t in zip(bands.items(), take):
        keep += [idx[k] for k in rng.choice(len(idx), size=int(t), replace=False)]
    return [pairs[k] for k in sorted(keep)]


def _tilted_pairs(odo: Any, cfg: dict[str, Any], seed: int) -> tuple[list, dict[str, Any]]:
    """RotKITTI-style pairs whose source carries a mount tilt (the scans are cast later)."""
    from umereg.benchmarks.builders import ROT_BINS, BuiltPair, _pose_pair, _valid_frames, _yaw_into_bin, \
        bin_label, candidate_pairs
    from umereg.geometry import invert_T, make_T, rotation_angle_deg, rotation_z

    rng = np.random.default_rng(seed)
    seqs, I, J = [], [], []
    for seq in cfg["sequences"]:
        i, j, _, _ = candidate_pairs(odo.poses(seq), _valid_frames(odo, seq), 0.0, float(cfg["max_distance"]), 0.0, 1)
        seqs += [seq] * len(i)
        I.append(i)
        J.append(j)
    I = np.concatenate(I) if I else np.zeros(0, np.int64)
    J = np.concatenate(J) if J else np.zeros(0, np.int64)
    n = len(I)
    lo_t, hi_t = (float(v) for v in cfg["tilt_deg"])
    roll, pitch = tilt_roll_pitch(rng.uniform(lo_t, hi_t, n), rng.uniform(-180.0, 180.0, n))
    roll, pitch = np.round(roll, 3), np.round(pitch, 3)  # the metadata then describes the mount exactly
    M = _mount_rotations(roll, pitch)
    R_rel = np.zeros((n, 3, 3))
    for seq in set(seqs):
        sel = np.array([s == seq for s in seqs])
        P = odo.poses(seq)
        R_rel[sel] = np.einsum("nki,nkj->nij", P[J[sel], :3, :3], P[I[sel], :3, :3])  # R_j^T R_i
    R = R_rel @ M
    rot = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))

    def make(k: int, **md: Any) -> Any:
        base = _pose_pair(odo, seqs[k], int(I[k]), int(J[k]))
        Mt = np.eye(4)
        Mt[:3, :3] = M[k]
        T = base.T_target_source @ Mt
        meta = dict(base.metadata)
        meta.update(pose_rotation_deg=meta["rotation_deg"], rotation_deg=float(rotation_angle_deg(T[:3, :3])),
                    tilt_roll_deg=float(roll[k]), tilt_pitch_deg=float(pitch[k]),
                    tilt_deg=float(np.degrees(np.arccos(np.clip(M[k][2, 2], -1.0, 1.0)))), **md)
        return BuiltPair(base.sequence, base.source_frame, base.target_frame, T, meta, id_suffix="+tilt")

    out, comp = [], {}
    bins, counts = ROT_BINS, list(cfg["counts"])
    for b, ((lo, hi), cnt) in enumerate(zip(bins, counts)):
        last = b == len(bins) - 1
        label = bin_label(lo, hi, last)
        inb = np.nonzero((rot >= lo) & ((rot < hi) | (last & (rot <= hi))))[0]
        take = np.sort(inb[rng.permutation(len(inb))[: int(cnt)]]) if len(inb) else inb
        for k in take:
            out.append(make(int(k), rotation_bin=label, augmented=False))
        n_aug, short = 0, int(cnt) - len(take)
        if short > 0 and cfg.get("augment") and n:
            for k in rng.permutation(n):
                if n_aug >= short:
                    break
                p = make(int(k))
                psi = _yaw_into_bin(p.T_target_source[:3, :3], lo, hi, rng, last)
                if psi is None:
                    continue
                S = make_T(rotation_z(psi), np.zeros(3))
                T = p.T_target_source @ invert_T(S)
                p.metadata.update(rotation_bin=label, augmented=True, extra_yaw_deg=psi,
                                  tilted_rotation_deg=p.metadata["rotation_deg"],
                                  rotation_deg=float(rotation_angle_deg(T[:3, :3])))
                out.append(BuiltPair(p.sequence, p.source_frame, p.target_frame, T, p.metadata, S, id_suffix="+tilt"))
                n_aug += 1
        comp[label] = {"requested": int(cnt), "candidates": int(len(inb)), "real": int(len(take)),
                       "augmented": n_aug, "total": int(len(take)) + n_aug}
    return out, comp


def _cast_tilted_sources(pairs: list, odo: Any, seqs: dict[str, SynthSequence], sensors: dict[str, Any],
                         out_dir: Path) -> None:
    """Ray-cast every tilted source from ``T_world_level @ mount_tilt_T(roll, pitch)``."""
    from umereg import sim
    from umereg.sim.world import cached_world

    out_dir.mkdir(parents=True, exist_ok=True)
    for p in sorted(pairs, key=lambda q: q.sequence):  # one world at a time
        sq = seqs[p.sequence]
        T_ws = odo.poses(p.sequence)[p.source_frame] @ sim.mount_tilt_T(p.metadata["tilt_roll_deg"],
                                                                          p.metadata["tilt_pitch_deg"])
        rng = np.random.default_rng([int(sq.seed), int(sq.world_seed), int(p.source_frame), int(p.target_frame), 0x7117])
        pts = sim.scan(cached_world(int(sq.world_seed)), T_ws, sensors.get(sq.sensor, sq.sensor), rng)
        rot = "r" if p.source_transform is not None else ""
        path = out_dir / f"{p.sequence}_{p.source_frame:06d}_{p.target_frame:06d}{rot}.bin"
        pts.astype("<f4").tofile(path)
        p.source_file = path
        p.metadata["n_points_source"] = int(len(pts))


def _fov_sources(pairs: list, odo: Any, cfg: dict[str, Any], rng: np.random.Generator, out_dir: Path) -> None:
    """Cut each pair's source scan to a random horizontal FOV (in its own sensor frame)."""
    from umereg.sim import limit_fov

    out_dir.mkdir(parents=True, exist_ok=True)
    lo, hi = (float(v) for v in cfg["fov_deg"])
    for p in pairs:
        fov = round(float(rng.uniform(lo, hi)), 1)
        centre = round(float(rng.uniform(-180.0, 180.0)), 1)
        raw = np.fromfile(odo.scan_path(p.sequence, p.source_frame), dtype="<f4").reshape(-1, 4)
        cut = limit_fov(raw, fov, centre)
        path = out_dir / f"{p.sequence}_{p.source_frame:06d}_{p.target_frame:06d}.bin"
        cut.astype("<f4").tofile(path)
        p.source_file = path
        p.id_suffix = "+fov"
        p.metadata.update(fov_deg=fov, fov_centre_deg=centre, n_points_full=int(len(raw)), n_points_source=int(len(cut)))


def build_synthetic_hard(root: str | Path, spec: dict[str, Any] | None = None, console: Any = None) -> Path:
    """Simulate the hard benchmark's sequences and build its lists into ``root`` (must not exist)."""
    from umereg.benchmarks.builders import ScanCache, add_overlaps, bin_label, build_kitti_pairs, \
        build_rotation_pairs, write_benchmark

    spec = spec or SPEC_HARD_V1
    root = Path(root)
    if root.exists():
        raise InputError(f"{root} exists; remove it or pass --rebuild")
    unknown = [n for n in spec["lists"] if n not in HARD_LIST_NAMES]
    if unknown:
        raise InputError(f"unknown hard list(s) {unknown}; choose from {', '.join(HARD_LIST_NAMES)}")
    t0 = time.perf_counter()
    simulator = simulator_fingerprint()
    sensors = {**held_out_sensors(), **held_out_sensors_hard()}
    seqs = {s.sequence: s for s in spec["sequences"]}
    tmp = root.with_name(f".{root.name}.partial-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        for seq in spec["sequences"]:
            if console is not None:
                console.print(f"simulating sequence {seq.sequence}: world {seq.world_seed}, {seq.sensor}, {seq.frames} frames",
                              highlight=False)
            _simulate(tmp, seq, sensors, progress=console is not None)
        odo = KittiOdometry(tmp, name=spec["version"])
        cache = ScanCache(odo)
        used = sorted({s.sensor for s in spec["sequences"] if s.sensor in sensors})
        base = {"seed": int(spec["seed"]),
                "dataset": {"name": spec["version"], "root": spec["version"], "sequences": sorted(seqs)},
                "overlap_definition": "share of source points (0.3 m voxels) with a target point (0.3 m voxels) "
                                      "within 0.6 m after GT",
                "synthetic": {"spec": _hard_spec_json(spec), "sensors": _sensor_json({k: sensors[k] for k in used})}}
        lists, comp = {}, {}
        for name, cfg in spec["lists"].items():
            if console is not None:
                console.print(f"building list {name}", highlight=False)
            seed = _sub_seed(spec["seed"], name)
            if cfg["protocol"] == "rotkitti" and name == "tilted":
                pairs, composition = _tilted_pairs(odo, cfg, seed)
                _cast_tilted_sources(pairs, odo, seqs, sensors, tmp / SOURCES_DIR / name)
            elif cfg["protocol"] == "rotkitti":
                pairs, composition = build_rotation_pairs(
                    odo, cfg["sequences"], counts=cfg["counts"], max_distance=float(cfg["max_distance"]),
                    augment=bool(cfg.get("augment")), seed=seed)
            elif cfg["protocol"] == "kitti":
                bands = [tuple(b) for b in cfg["bands"]]
                rng = np.random.default_rng(seed)
                pairs = build_kitti_pairs(odo, cfg["sequences"], bands=bands, seed=seed)
                found = {bin_label(lo, hi): 0 for lo, hi in bands}
                for p in pairs:
                    found[p.metadata["distance_band"]] += 1
                pairs = _subsample_bands(pairs, cfg.get("n"), rng)
                composition = {label: {"found": found[label],
                                       "kept": sum(p.metadata["distance_band"] == label for p in pairs)} for label in found}
                if name == "fov":
                    _fov_sources(pairs, odo, cfg, rng, tmp / SOURCES_DIR / name)
            else:
                raise InputError(f"unknown protocol {cfg['protocol']!r} for list {name}")
            for p in pairs:
                sq = seqs[p.sequence]
                p.metadata.update(world_seed=int(sq.world_seed), sensor=sq.sensor)
            add_overlaps(pairs, cache)
            path = write_benchmark(tmp / "benchmarks", name, pairs, odo,
                                   {**base, "kind": name, "protocol": cfg["protocol"], "parameters": cfg,
                                    "composition": composition})
            man = json.loads(path.with_name(f"{name}.manifest.json").read_text())
            lists[name] = {"file": f"benchmarks/{path.name}", "n_pairs": man["n_pairs"], "sha256": man["sha256"]["jsonl"],
                           "n_augmented": man["n_augmented"]}
            comp[name] = composition
        manifest = {
            "generator": "umereg.benchmarks.synthetic",
            "version": spec["version"],
            "builder_version": BUILDER_VERSION,
            "regenerate": f"umereg make-benchmark --dataset synthetic --kinds {','.join(spec['lists'])} --rebuild",
            "spec": _hard_spec_json(spec),
            "sensors": _sensor_json({k: sensors[k] for k in used}),
            "simulator": simulator,
            "lists": lists,
            "composition": comp,
            "scans_sha256": _digest_scans(tmp),
            "sources_sha256": _digest_dir(tmp, SOURCES_DIR),
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        (tmp / "build_time_s.txt").write_text(f"{time.perf_counter() - t0:.1f}\n")  # informative, not hashed
        try:
            os.replace(tmp, root)
        except OSError:
            if not (root / "manifest.json").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root


def _open_hard(name: str, root: str | Path | None) -> PairList:
    from rich.console import Console

    path = ensure_synthetic_benchmark(root, console=Console(stderr=True), spec=SPEC_HARD_V1)
    man = json.loads((path / "manifest.json").read_text())
    if name not in (man.get("lists") or {}):
        raise InputError(f"{path} ({man.get('version', '?')}) holds no list {name!r}; its lists: "
                         f"{', '.join(man.get('lists') or {})}")
    version = man.get("version", HARD_VERSION)
    pl = load_jsonl(path / man["lists"][name]["file"], base=path, name=f"{version}:{name}")
    pl.info.update(root=str(path))
    return pl
