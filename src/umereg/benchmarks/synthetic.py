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


def default_cache_dir() -> Path:
    base = os.environ.get("UMEREG_CACHE")
    return (Path(base).expanduser() if base else Path.home() / ".cache" / "umereg") / SYNTHETIC_VERSION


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


def _simulate(out_dir: Path, seq: SynthSequence) -> None:
    try:
        from umereg import sim
    except ImportError as exc:  # pragma: no cover
        raise InputError(f"the synthetic benchmark needs umereg.sim ({exc})") from None
    if not hasattr(sim, "simulate_sequence"):
        raise InputError("umereg.sim.simulate_sequence is not available in this install")
    sensors = held_out_sensors()
    sensor = sensors.get(seq.sensor, seq.sensor)
    kw = dict(frames=seq.frames, sensor=sensor, world_seed=seq.world_seed, seed=seq.seed, sequence=seq.sequence)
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
    root = Path(root).expanduser() if root is not None else default_cache_dir()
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
    """One list of the synthetic benchmark (``kitti``, ``rotkitti``, ``lokitti``, ``consecutive``)."""
    if name not in LIST_NAMES:
        raise InputError(f"synthetic benchmark lists: {', '.join(LIST_NAMES)} (got {name!r})")
    from rich.console import Console

    path = ensure_synthetic_benchmark(root, console=Console(stderr=True))
    pl = load_jsonl(path / "benchmarks" / f"{name}.jsonl", base=path, name=f"{SYNTHETIC_VERSION}:{name}")
    pl.info.update(root=str(path))
    return pl
