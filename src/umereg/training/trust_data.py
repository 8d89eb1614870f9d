"""The trust data set: registrations with their signals and labels (issue "Answers you can trust").

    python -m umereg.training.trust_fit build --part train      # raw scans simulated in training worlds
    python -m umereg.training.trust_fit build --part val_synth  # held-out synthetic lists (worlds >= 1000)
    python -m umereg.training.trust_fit build --part val_real   # real KITTI pairs (../shared/data/kitti)

``build`` registers pairs with ``umereg.Registrar`` (each cloud prepared once, one
thread) and appends one JSON row per registration to ``training/trust/<part>.jsonl``:
the pipeline's ``info["signals"]`` and ``info["passes"]``, the errors against the ground
truth and the label ``correct`` (RRE <= 1.5 deg and RTE <= 0.6 m). A rerun skips rows
already written, and stops (between groups) once ``--cpu-budget`` CPU seconds are spent.
Fitting (``umereg.training.trust_fit``) reads only these rows.

Rows (``kind``):

* ``pair``: a registration problem with an overlap (it may fail: a wrong answer);
* ``negative``: two clouds that do not overlap - any answer is wrong (``neg_type``):
  ``cross_world`` (a source from one simulated world, a target from another),
  ``same_world_far`` (> 120 m apart in one world), ``cross_sequence`` /
  ``same_sequence_far`` (the same on the held-out lists), and on real KITTI, whose seven
  frames all lie within 12 m of each other (no real pair is far enough apart):
  ``cropped`` (the part of one scan more than 22 m ahead of frame 0 against the part of
  another behind frame 0), ``mirrored`` (a scan mirrored left-right, y -> -y, against a
  real scan: no rigid motion maps a street to its mirror image) and ``cross_domain`` (a
  real scan against a held-out simulated one).

Data of each part:

* ``train``: raw scans simulated in TRAINING worlds (< 900; the val worlds 900-903 left
  out), half drawn like ``configs/train_outdoor_hard.json`` and half like
  ``configs/train_outdoor.json``, registered with the default outdoor preset, in groups
  with negatives among the group's clouds;
* ``train_sem`` (kept for reference, not fitted on): the cached SEM pairs of
  ``runs/train_cache_hard`` registered with ``sem.method = voxel``; their 0.3 m-grid,
  45 m-cropped points make wrong answers look better aligned than on raw scans. The
  absolute poses of a cached pair (for the same-world distance) come from
  ``umereg.sim.pair_poses`` with its spec;
* ``val_synth``: pairs drawn from the held-out lists ``kitti``, ``rotkitti`` and
  ``lokitti`` (synthetic_v1, worlds 1000-1002, held-out sensors), registered from the raw
  scans with the default outdoor preset, plus negatives among the clouds of each group;
* ``val_real``: the 21 real pairs of ``pairs.txt`` as given and each with a random yaw
  of its source, plus the real negatives above.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np

NORMAL = (1.5, 0.6)  # (deg, m): the label "correct"
FAR_M = 120.0
ROWS_DIR = Path("training/trust")
CACHE_DIR = Path("runs/train_cache_hard")
KITTI_ROOT = Path("../shared/data/kitti")
MODEL_OUT = Path("src/umereg/weights/trust_outdoor.json")
PARTS = ("train", "train_sem", "val_synth", "val_real")


# =========================================================================== rows


class Rows:
    """Append-only JSONL of one part; knows the ids already written."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.done: set[str] = set()
        if self.path.is_file():
            for line in self.path.read_text().splitlines():
                if line.strip():
                    self.done.add(json.loads(line)["id"])

    def write(self, row: dict) -> None:
        with self.path.open("a") as fh:
            fh.write(json.dumps(row, default=_json_default) + "\n")
        self.done.add(row["id"])


def _json_default(o: Any):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def load_rows(paths: Iterable[Path]) -> list[dict]:
    out = []
    for p in paths:
        p = Path(p)
        if p.is_file():
            out.extend(json.loads(line) for line in p.read_text().splitlines() if line.strip())
    return out


def _registrar(voxel_sem: bool, weights: str | Path | None = None):
    """The registrar the rows are built with: the outdoor preset, one thread; ``weights``: a
    learned-coloring checkpoint instead of the packaged one (to re-validate a candidate)."""
    import umereg

    over = {"n_threads": 1}
    if voxel_sem:
        over["sem.method"] = "voxel"
    if weights is not None:
        if not Path(weights).is_file():
            raise FileNotFoundError(f"weights file not found: {weights}")
        over.update({"coloring.kind": "learned", "coloring.weights": str(weights)})
    cfg = umereg.preset("outdoor").with_overrides(**over)
    return umereg.Registrar(cfg), cfg


def _register(reg, src, tgt, T_gt: np.ndarray | None, *, part: str, rid: str, kind: str, neg_type: str | None,
              group: str, meta: dict, cpu_prep: float) -> dict:
    from umereg.metrics import registration_errors

    c0 = time.process_time()
    res = reg.register(src, tgt)
    cpu = time.process_time() - c0
    rre = rte = None
    if T_gt is not None:
        e_r, e_t = registration_errors(res.T_target_source, T_gt)
        rre, rte = float(e_r), float(e_t)
    correct = kind == "pair" and rre is not None and rre <= NORMAL[0] and rte <= NORMAL[1]
    return {
        "part": part, "id": rid, "kind": kind, "neg_type": neg_type, "group": group, "correct": bool(correct),
        "rre": rre, "rte": rte, "passes": int(res.info["passes"]), "confidence": float(res.confidence),
        "fitness": float(res.fitness), "signals": res.info["signals"], "meta": meta,
        "cpu_s": round(cpu + cpu_prep, 3), "T": np.asarray(res.T_target_source).round(6).tolist(),
    }


class _Budget:
    def __init__(self, seconds: float):
        self.seconds = float(seconds)
        self.t0 = time.process_time()

    @property
    def used(self) -> float:
        return time.process_time() - self.t0

    def spent(self) -> bool:
        return self.seconds > 0 and self.used >= self.seconds


class _Prepared:
    """Prepare each cloud once (CPU seconds charged to the first row that uses it)."""

    def __init__(self, reg):
        self.reg = reg
        self.clouds: dict[Any, Any] = {}
        self.pending_cpu = 0.0

    def get(self, key: Any, load, role: str):
        if key not in self.clouds:
            c0 = time.process_time()
            self.clouds[key] = self.reg.prepare(load(), name=str(key)[:60], role=role)
            self.pending_cpu += time.process_time() - c0
        return self.clouds[key]

    def take_cpu(self) -> float:
        c, self.pending_cpu = self.pending_cpu, 0.0
        return c


# =========================================================================== train


def sim_world_poses(spec: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(T_world_source, T_world_target)`` of a cached training pair, in the frames of the
    cached clouds (tilted mount and training yaw included): the pose search of
    ``umereg.sim.simulate_pair`` replayed with its own random stream, without ray casting."""
    from umereg.geometry import invert_T, make_T, rotation_z
    from umereg.sim.pairs import pair_poses
    from umereg.sim.sensors import get_sensor
    from umereg.sim.world import cached_world

    world_seed = int(spec["world_seed"])
    T_s, T_t = pair_poses(cached_world(world_seed), world_seed, get_sensor(spec["sensor"]).mount_height,
                          float(spec["distance_m"]), float(spec["heading_deg"]), int(spec["sim_seed"]),
                          tuple(spec.get("tilt_src", (0, 0))), tuple(spec.get("tilt_tgt", (0, 0))))
    Y_s = make_T(rotation_z(float(spec["yaw_src"])), np.zeros(3))
    Y_t = make_T(rotation_z(float(spec["yaw_tgt"])), np.zeros(3))
    return T_s @ invert_T(Y_s), T_t @ invert_T(Y_t)


def _cache_index(cache_dir: Path) -> list[dict]:
    out = []
    for f in sorted(cache_dir.glob("*.npz")):
        try:
            with np.load(f) as z:
                spec = json.loads(str(z["meta"])).get("spec")
        except Exception:  # noqa: BLE001 - a half-written file of a running generator
            continue
        if spec:
            out.append({"key": f.stem, "path": str(f), "spec": spec})
    return out


def _sem_groups(n_groups: int, seed: int, log):
    """Groups of six cached training pairs (two from each of three worlds), SEM points."""
    index = [e for e in _cache_index(CACHE_DIR) if int(e["spec"]["world_seed"]) < 900]
    by_world: dict[int, list[dict]] = {}
    for e in index:
        by_world.setdefault(int(e["spec"]["world_seed"]), []).append(e)
    worlds = sorted(w for w, es in by_world.items() if len(es) >= 2)
    rng = np.random.default_rng([seed, 0x7257])
    order = [int(w) for w in rng.permutation(worlds)]
    log(f"train_sem: {len(index)} cached training pairs in {len(by_world)} worlds, {len(worlds)} with >= 2 pairs")
    for g in range(n_groups):
        ws = order[3 * g: 3 * g + 3]
        if len(ws) < 3:
            return
        members = []
        for w in ws:
            es = sorted(by_world[w], key=lambda e: e["key"])
            pick = rng.choice(len(es), 2, replace=False)
            members.extend(dict(es[int(i)]) for i in sorted(pick))

        def load(members=members):
            for e in members:
                with np.load(e["path"]) as z:
                    e["src"], e["tgt"], e["T"] = z["src"].astype(np.float64), z["tgt"].astype(np.float64), z["T"].copy()
        yield members, load


def _raw_groups(n_groups: int, seed: int, log, configs=(Path("configs/train_outdoor_hard.json"),
                                                          Path("configs/train_outdoor.json"))):
    """Groups of six freshly simulated raw training pairs (two in each of three training
    worlds), kept as raw scans - no SEM, no crop - so that they go through the whole
    pipeline as at inference. Even groups are drawn like the hard training data
    (``pair_specs`` of train_outdoor_hard.json: HDL-64 / HDL-32 / VLP-16, 0.5-75 m, random
    yaw, tilted mounts, limited FOV), odd ones like the first training data
    (train_outdoor.json: HDL-64 / HDL-32, 5-50 m, random yaw), which register more often."""
    import hashlib
    from dataclasses import asdict, replace

    from umereg.training.config import load_train_config
    from umereg.training.data import pair_specs, yaw_pair
    from umereg.sim import limit_fov, simulate_pair

    cfgs = [load_train_config(c).data for c in configs]
    offset = [0, 120]  # the second list starts at other worlds
    specs = [pair_specs(c, "train", 6 * n_groups + o, seed + 0x7A3 + i)[o:] for i, (c, o) in enumerate(zip(cfgs, offset))]
    log(f"train: simulated pairs drawn like {', '.join(map(str, configs))} (training worlds only)")
    for g in range(n_groups):
        which = g % len(cfgs)
        members = []
        for k in range(6):
            sp = specs[which][6 * (g // len(cfgs)) + k]
            if k % 2 == 1:  # two pairs per world
                sp = replace(sp, world_seed=members[-1]["spec"]["world_seed"])
            d = asdict(sp)
            d = {**d, "tilt_src": list(d["tilt_src"]), "tilt_tgt": list(d["tilt_tgt"]),
                 "fov_src": list(d["fov_src"]), "fov_tgt": list(d["fov_tgt"])}
            key = hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]
            members.append({"key": key, "spec": d, "_spec": sp, "data": Path(configs[which]).stem})

        def load(members=members):
            for e in members:
                sp = e["_spec"]
                s, t, T = simulate_pair(world_seed=sp.world_seed, sensor=sp.sensor, distance_m=sp.distance_m,
                                        yaw_deg=sp.heading_deg, seed=sp.sim_seed, source_tilt_deg=tuple(sp.tilt_src),
                                        target_tilt_deg=tuple(sp.tilt_tgt))
                s, t = limit_fov(s, *sp.fov_src), limit_fov(t, *sp.fov_tgt)
                e["src"], e["tgt"], e["T"] = yaw_pair(s[:, :3].astype(np.float64), t[:, :3].astype(np.float64), T,
                                                      sp.yaw_src, sp.yaw_tgt)
        yield members, load


def build_train(out: Path, n_groups: int, seed: int, budget: _Budget, log, raw: bool = True,
                weights: str | Path | None = None) -> None:
    """``train`` (raw simulated scans, full pipeline) or ``train_sem`` (cached SEM points)."""
    from umereg.geometry import invert_T

    part = "train" if raw else "train_sem"
    rows = Rows(out / f"{part}.jsonl")
    reg, _ = _registrar(voxel_sem=not raw, weights=weights)
    groups = _raw_groups(n_groups, seed, log) if raw else _sem_groups(n_groups, seed, log)
    for g, (members, load) in enumerate(groups):
        if budget.spent():
            log(f"{part}: CPU budget spent ({budget.used:.0f} s) before group {g}")
            break
        group = f"g{g:02d}"
        c0 = time.process_time()
        load()
        poses = {}
        for e in members:
            Ts, Tt = sim_world_poses(e["spec"])
            err = np.abs(invert_T(Tt) @ Ts - e["T"]).max()
            poses[e["key"]] = (Ts, Tt) if err < 1e-3 else None
            if err >= 1e-3:
                log(f"train: pose replay of {e['key']} off by {err:.3g}: no same-world negatives from it")
        c_load = time.process_time() - c0
        budget.t0 += c_load  # simulation / loading is not registration
        log(f"{part} group {g}: clouds loaded in {c_load:.1f} CPU s (not counted in the budget)")
        prep = _Prepared(reg)
        # positives (and hard cases)
        for e in members:
            rid = f"pair/{e['key']}"
            if rid in rows.done:
                continue
            s = prep.get(("s", e["key"]), lambda e=e: e["src"], "source")
            t = prep.get(("t", e["key"]), lambda e=e: e["tgt"], "target")
            sp = e["spec"]
            meta = {"key": e["key"], "spec": e["spec"], "data": e.get("data", "train_cache_hard"), "world": sp["world_seed"], "sensor": sp["sensor"],
                    "distance_m": sp["distance_m"], "heading_deg": sp["heading_deg"],
                    "tilted": any(sp.get(k, [0, 0]) != [0.0, 0.0] for k in ("tilt_src", "tilt_tgt")),
                    "fov_limited": any(sp.get(k, [360, 0])[0] < 360 for k in ("fov_src", "fov_tgt"))}
            row = _register(reg, s, t, e["T"], part=part, rid=rid, kind="pair", neg_type=None, group=group,
                            meta=meta, cpu_prep=prep.take_cpu())
            rows.write(row)
            log(f"{part} {rid}: w{sp['world_seed']} {sp['distance_m']:.0f} m rre {row['rre']:.2f} rte {row['rte']:.2f} "
                f"ok {row['correct']} passes {row['passes']} cpu {row['cpu_s']:.1f} (total {budget.used:.0f})")
        # negatives among the group's clouds: two same-world > 120 m apart, two cross-world
        negs = []
        for i in range(0, 6, 2):
            a, b = members[i], members[i + 1]
            for x, y in ((a, b), (b, a)):
                if poses.get(x["key"]) and poses.get(y["key"]):
                    T = invert_T(poses[y["key"]][1]) @ poses[x["key"]][0]
                    dist = float(np.linalg.norm(T[:3, 3]))
                    if dist > FAR_M:
                        negs.append(("same_world_far", x, y, T, dist))
        same = negs[:2]
        cross = [("cross_world", members[0], members[3], None, None), ("cross_world", members[2], members[5], None, None),
                 ("cross_world", members[4], members[1], None, None)]
        for neg_type, x, y, T, dist in same + cross[: 4 - len(same)]:
            rid = f"neg/{neg_type}/{x['key']}/{y['key']}"
            if rid in rows.done:
                continue
            s = prep.get(("s", x["key"]), lambda x=x: x["src"], "source")
            t = prep.get(("t", y["key"]), lambda y=y: y["tgt"], "target")
            meta = {"world_src": x["spec"]["world_seed"], "world_tgt": y["spec"]["world_seed"],
                    "source_key": x["key"], "target_key": y["key"], "distance_m": dist}
            row = _register(reg, s, t, T, part=part, rid=rid, kind="negative", neg_type=neg_type, group=group,
                            meta=meta, cpu_prep=prep.take_cpu())
            rows.write(row)
            log(f"{part} {rid}: fit {row['signals']['fitness@0.2']:.3f} agree {row['signals']['agreement']:.1f} "
                f"passes {row['passes']} cpu {row['cpu_s']:.1f} (total {budget.used:.0f})")


# =========================================================================== held-out synthetic


def build_val_synth(out: Path, n_pairs: int, seed: int, budget: _Budget, log, group_size: int = 8,
                    negatives: int = 4, weights: str | Path | None = None) -> None:
    """``negatives``: per group of ``group_size`` pairs, up to half of them same-sequence
    clouds > 120 m apart, the rest cross-sequence (the clouds are prepared already: a
    negative costs only the pair's matching, selection and ICP)."""
    from umereg.benchmarks.synthetic import open_synthetic
    from umereg.datasets import KittiOdometry
    from umereg.geometry import invert_T

    rows = Rows(out / "val_synth.jsonl")
    lists = {name: open_synthetic(name) for name in ("kitti", "rotkitti", "lokitti")}
    root = Path(lists["kitti"].info["root"])
    odo = KittiOdometry(root)
    rng = np.random.default_rng([seed, 0x5A17])
    per = [n_pairs - 2 * (n_pairs // 3), n_pairs // 3, n_pairs // 3]  # kitti gets the remainder
    chosen = []
    for (name, pl), k in zip(lists.items(), per):
        idx = sorted(int(i) for i in rng.choice(len(pl), min(k, len(pl)), replace=False))
        chosen.extend((name, pl[i]) for i in idx)
    order = rng.permutation(len(chosen))
    chosen = [chosen[int(i)] for i in order]
    log(f"val_synth: {len(chosen)} pairs from {root}")
    reg, _ = _registrar(voxel_sem=False, weights=weights)

    def world_pose(pair, which: str) -> np.ndarray:
        seq = pair.metadata["sequence"]
        frame = int(pair.metadata["source_frame" if which == "s" else "target_frame"])
        P = odo.poses(seq)[frame]
        cloud = pair.source if which == "s" else pair.target
        A = getattr(cloud, "transform", None)
        return P @ invert_T(np.asarray(A)) if A is not None else P

    for g0 in range(0, len(chosen), group_size):
        if budget.spent():
            log(f"val_synth: CPU budget spent ({budget.used:.0f} s) at pair {g0}")
            break
        group = f"v{g0 // group_size:02d}"
        members = chosen[g0: g0 + group_size]
        prep = _Prepared(reg)
        for name, pair in members:
            rid = f"pair/{name}/{pair.id}"
            if rid in rows.done:
                continue
            s = prep.get(("s", pair.source), pair.load_source, "source")
            t = prep.get(("t", pair.target), pair.load_target, "target")
            meta = {"list": name, "pair": pair.id, "sequence": pair.metadata.get("sequence"),
                    "distance_m": pair.metadata.get("distance_m"), "rotation_deg": pair.metadata.get("rotation_deg"),
                    "overlap": pair.metadata.get("overlap")}
            row = _register(reg, s, t, pair.T_target_source, part="val_synth", rid=rid, kind="pair", neg_type=None,
                            group=group, meta=meta, cpu_prep=prep.take_cpu())
            rows.write(row)
            log(f"val_synth {rid}: rre {row['rre']:.2f} rte {row['rte']:.2f} ok {row['correct']} "
                f"passes {row['passes']} cpu {row['cpu_s']:.1f} (total {budget.used:.0f})")
        # negatives: sources of this group against targets of this group that are > 120 m
        # away in the same sequence or in another sequence (another world)
        cands = []
        for i, (na, a) in enumerate(members):
            for j, (nb, b) in enumerate(members):
                if i == j:
                    continue
                sa, sb = a.metadata["sequence"], b.metadata["sequence"]
                if sa != sb:
                    cands.append(("cross_sequence", na, a, nb, b, None, None))
                else:
                    T = invert_T(world_pose(b, "t")) @ world_pose(a, "s")
                    dist = float(np.linalg.norm(T[:3, 3]))
                    if dist > FAR_M:
                        cands.append(("same_sequence_far", na, a, nb, b, T, dist))
        picks = [c for c in cands if c[0] == "same_sequence_far"][: negatives // 2]
        picks += [c for c in cands if c[0] == "cross_sequence"][: negatives - len(picks)]
        for neg_type, na, a, nb, b, T, dist in picks:
            rid = f"neg/{neg_type}/{na}/{a.id}/{nb}/{b.id}"
            if rid in rows.done:
                continue
            s = prep.get(("s", a.source), a.load_source, "source")
            t = prep.get(("t", b.target), b.load_target, "target")
            meta = {"source": f"{na}/{a.id}", "target": f"{nb}/{b.id}", "distance_m": dist,
                    "seq_src": a.metadata["sequence"], "seq_tgt": b.metadata["sequence"]}
            row = _register(reg, s, t, T, part="val_synth", rid=rid, kind="negative", neg_type=neg_type, group=group,
                            meta=meta, cpu_prep=prep.take_cpu())
            rows.write(row)
            log(f"val_synth {rid}: fit {row['signals']['fitness@0.2']:.3f} agree {row['signals']['agreement']:.1f} "
                f"passes {row['passes']} cpu {row['cpu_s']:.1f} (total {budget.used:.0f})")


# =========================================================================== real KITTI


def _real_problems(seed: int, kitti_root: Path = KITTI_ROOT):
    """The val_real registration problems in build order: ``(rid, (source key, load), (target
    key, load), T_gt or None, kind, neg_type, meta)``; a key of None marks a cloud used once
    (not worth keeping prepared). Shared by :func:`build_val_real` and :func:`resignal`."""
    from umereg.benchmarks.synthetic import open_synthetic
    from umereg.datasets.base import read_points_file
    from umereg.datasets.kitti import read_pairs_table
    from umereg.geometry import invert_T, make_T, rotation_z, transform_points

    table = read_pairs_table(kitti_root / "pairs.txt")
    scan = lambda seq, f: read_points_file(kitti_root / "sequences" / seq / "velodyne" / f"{f}.bin")  # noqa: E731
    rng = np.random.default_rng([seed, 0x4EA1])
    yaws = rng.uniform(-180.0, 180.0, len(table))

    for seq, a, b, T in table:
        yield (f"pair/{seq}/{a}-{b}", (("s", seq, a), lambda seq=seq, a=a: scan(seq, a)),
               (("t", seq, b), lambda seq=seq, b=b: scan(seq, b)), T, "pair", None,
               {"variant": "as_given", "distance_m": float(np.linalg.norm(T[:3, 3]))})
    for k, (seq, a, b, T) in enumerate(table):
        Y = make_T(rotation_z(float(yaws[k])), np.zeros(3))
        yield (f"pair/{seq}/{a}-{b}/yaw{yaws[k]:.1f}",
               (None, lambda Y=Y, seq=seq, a=a: transform_points(Y, scan(seq, a))),
               (("t", seq, b), lambda seq=seq, b=b: scan(seq, b)), T @ invert_T(Y), "pair", None,
               {"variant": "random_yaw", "yaw_deg": float(yaws[k]), "distance_m": float(np.linalg.norm(T[:3, 3]))})
    # ---- negatives. Every frame's position along the road: frame -> frame 0 transforms.
    to0 = {"000000": np.eye(4)}
    for seq, a, b, T in table:
        if b == "000000":
            to0[a] = T
    seq = "00"

    def crop(frame: str, ahead: bool) -> np.ndarray:
        pts = scan(seq, frame)
        x0 = transform_points(to0[frame], pts)[:, 0]  # x in frame 0's coordinates (the road's direction)
        return pts[x0 > 22.0] if ahead else pts[x0 < 0.0]

    crops = [("000015", "000000"), ("000000", "000015"), ("000005", "000003"), ("000003", "000005"),
             ("000002", "000015"), ("000015", "000003"), ("000005", "000000"), ("000001", "000004")]
    for i, (fa, fb) in enumerate(crops):
        # even rows: ahead-crop source vs behind-crop target; odd rows the other way round
        sa, sb = (True, False) if i % 2 == 0 else (False, True)
        T = invert_T(to0[fb]) @ to0[fa]
        yield (f"neg/cropped/{fa}{'ahead' if sa else 'behind'}/{fb}{'ahead' if sb else 'behind'}",
               (("crop", fa, sa), lambda fa=fa, sa=sa: crop(fa, sa)),
               (("crop", fb, sb), lambda fb=fb, sb=sb: crop(fb, sb)),
               T, "negative", "cropped", {"source": fa, "target": fb, "source_part": "x0 > 22 m" if sa else "x0 < 0 m",
                                          "target_part": "x0 > 22 m" if sb else "x0 < 0 m", "gap_m": 22.0})
    M = np.diag([1.0, -1.0, 1.0, 1.0])
    for fa, fb in (("000001", "000000"), ("000015", "000000"), ("000004", "000002"), ("000000", "000005")):
        yield (f"neg/mirrored/{fa}/{fb}", (("mirror", fa), lambda fa=fa: transform_points(M, scan(seq, fa))),
               (("t", seq, fb), lambda fb=fb: scan(seq, fb)), None, "negative", "mirrored",
               {"source": f"{fa} mirrored y->-y", "target": fb})
    syn = open_synthetic("kitti")
    sp = [syn[0], syn[len(syn) // 2]]
    for i, (fa, fb) in enumerate((("000015", None), (None, "000000"), ("000002", None), (None, "000004"))):
        sy = sp[i // 2]
        if fa is not None:
            yield (f"neg/cross_domain/{fa}/synthetic:{sy.id}", (("s", seq, fa), lambda fa=fa: scan(seq, fa)),
                   (("syn_t", sy.id), sy.load_target), None, "negative", "cross_domain",
                   {"source": fa, "target": f"synthetic_v1 kitti {sy.id}"})
        else:
            yield (f"neg/cross_domain/synthetic:{sy.id}/{fb}", (("syn_s", sy.id), sy.load_source),
                   (("t", seq, fb), lambda fb=fb: scan(seq, fb)), None, "negative", "cross_domain",
                   {"source": f"synthetic_v1 kitti {sy.id}", "target": fb})


def build_val_real(out: Path, seed: int, budget: _Budget, log, kitti_root: Path = KITTI_ROOT,
                   weights: str | Path | None = None) -> None:
    rows = Rows(out / "val_real.jsonl")
    reg, _ = _registrar(voxel_sem=False, weights=weights)
    prep = _Prepared(reg)
    for rid, (skey, sload), (tkey, tload), T, kind, neg_type, meta in _real_problems(seed, kitti_root):
        if budget.spent():
            return log(f"val_real: CPU budget spent ({budget.used:.0f} s)")
        if rid in rows.done:
            continue
        if skey is None:  # one use: not kept
            c0 = time.process_time()
            s = reg.prepare(sload(), name=rid.split("/")[-2] + "yaw", role="source")
            prep.pending_cpu += time.process_time() - c0
        else:
            s = prep.get(skey, sload, "source")
        t = prep.get(tkey, tload, "target")
        row = _register(reg, s, t, T, part="val_real", rid=rid, kind=kind, neg_type=neg_type, group="real",
                        meta=meta, cpu_prep=prep.take_cpu())
        rows.write(row)
        log(f"val_real {rid}: rre {row['rre'] if row['rre'] is None else round(row['rre'], 2)} "
            f"fit {row['signals']['fitness@0.2']:.3f} agree {row['signals']['agreement']:.1f} ok {row['correct']} "
            f"passes {row['passes']} cpu {row['cpu_s']:.1f} (total {budget.used:.0f})")


# =========================================================================== new signals on old rows


def icp_cloud(raw: np.ndarray, cfg) -> tuple[np.ndarray, np.ndarray]:
    """``(PreparedCloud.icp.points, PreparedCloud.origin)`` of ``raw`` as ``Registrar.prepare``
    makes them (the SEM only for its mean, the local frame's origin), without the coloring,
    keypoints and descriptors: what a signal of the final alignment needs."""
    from umereg.geometry import voxel_downsample
    from umereg.inputs import as_points
    from umereg.sem import equalize

    raw = as_points(raw)
    origin = equalize(raw, cfg.sem, seed=cfg.seed).mean(axis=0)
    vox, _ = voxel_downsample(raw - origin, cfg.refinement.voxel_size)
    return np.ascontiguousarray(vox, dtype=np.float64), origin


def _problems(part: str, rows: list[dict], log, seed: int = 0):
    """``(row, (source key, load), (target key, load))`` for every stored row of ``part``,
    the clouds regenerated exactly as ``build`` made them (simulated again from the row's
    spec, read again from the lists / KITTI files). train: group by group."""
    by_id = {r["id"]: r for r in rows}
    if part == "train":
        n_groups = 1 + max(int(r["group"][1:]) for r in rows)
        for g, (members, load) in enumerate(_raw_groups(n_groups, seed, log)):
            mine = [r for r in rows if r["group"] == f"g{g:02d}"]
            if not mine:
                continue
            load()
            by_key = {e["key"]: e for e in members}
            for r in mine:
                if r["kind"] == "pair":
                    e = by_key[r["meta"]["key"]]
                    yield r, (("s", e["key"]), lambda e=e: e["src"]), (("t", e["key"]), lambda e=e: e["tgt"])
                else:
                    x, y = by_key[r["meta"]["source_key"]], by_key[r["meta"]["target_key"]]
                    yield r, (("s", x["key"]), lambda x=x: x["src"]), (("t", y["key"]), lambda y=y: y["tgt"])
    elif part == "val_synth":
        from umereg.benchmarks.synthetic import open_synthetic

        lists = {name: {p.id: p for p in open_synthetic(name)} for name in ("kitti", "rotkitti", "lokitti")}
        for r in rows:
            m = r["meta"]
            if r["kind"] == "pair":
                a = b = lists[m["list"]][m["pair"]]
                na = nb = m["list"]
            else:
                na, ia = m["source"].split("/", 1)
                nb, ib = m["target"].split("/", 1)
                a, b = lists[na][ia], lists[nb][ib]
            yield r, (("s", na, a.id), a.load_source), (("t", nb, b.id), b.load_target)
    elif part == "val_real":
        for rid, src, tgt, *_ in _real_problems(seed):
            if rid in by_id:
                yield by_id[rid], src if src[0] is not None else ((rid, "s"), src[1]), tgt
    else:
        raise ValueError(f"resignal: no regeneration for part {part!r}")


def resignal(rows_dir: Path, parts: Iterable[str], log, seed: int = 0, check_tol: float = 2e-3) -> dict:
    """Add the free-space signals (``umereg.freespace``) to every stored row of ``parts``,
    from the row's final transform ``T`` and the regenerated clouds - no registration - as
    ``Registrar.register`` computes them (``pipeline._signals``). Every row's stored
    ``fitness@d`` / ``fitness_reverse`` are recomputed on the same clouds as a check that the
    clouds are the ones that were registered (rows off by more than ``check_tol`` are
    reported and get NaN signals). Rewrites ``<part>.jsonl`` in place; returns a summary."""
    import umereg
    import small_gicp

    from umereg.freespace import SIGNALS, free_space
    from umereg.geometry import translation_T
    from umereg.refinement import IcpCloud, alignment_stats

    cfg = umereg.preset("outdoor")
    d = cfg.refinement.max_correspondence
    summary = {}
    for part in parts:
        path = Path(rows_dir) / f"{part}.jsonl"
        rows = load_rows([path])
        if not rows:
            continue
        c0 = time.process_time()
        cache: dict[Any, tuple[np.ndarray, np.ndarray, IcpCloud]] = {}
        fs_cpu, worst, bad, seen_ids = 0.0, 0.0, [], set()

        def get(key, load):
            if key not in cache:
                pts, origin = icp_cloud(load(), cfg)
                cloud = small_gicp.PointCloud(pts)
                cache[key] = (pts, origin, IcpCloud(pts, cloud, small_gicp.KdTree(cloud, num_threads=1)))
            return cache[key]

        group = None
        for r, (skey, sload), (tkey, tload) in _problems(part, rows, log, seed):
            if part == "train" and r["group"] != group:  # a train group's clouds are not used again
                cache.clear()
                group = r["group"]
            ps, os_, cs = get(skey, sload)
            pt, ot, ct = get(tkey, tload)
            T_local = translation_T(-ot) @ np.asarray(r["T"], dtype=np.float64) @ translation_T(os_)
            fwd = alignment_stats(cs, ct, T_local, (d,))[f"fitness@{d:g}"]
            rev = alignment_stats(ct, cs, np.linalg.inv(T_local), (d,))[f"fitness@{d:g}"]
            err = max(abs(fwd - r["signals"][f"fitness@{d:g}"]), abs(rev - r["signals"]["fitness_reverse"]))
            worst = max(worst, err)
            f0 = time.process_time()
            sig = free_space(ps, pt, T_local, -os_, -ot, d)
            fs_cpu += time.process_time() - f0
            if err > check_tol:
                bad.append((r["id"], err))
                sig = dict.fromkeys(SIGNALS, float("nan"))
            r["signals"].update(sig)
            seen_ids.add(r["id"])
        missing = [r["id"] for r in rows if r["id"] not in seen_ids]
        for r in rows:
            if r["id"] not in seen_ids:
                r["signals"].update(dict.fromkeys(SIGNALS, float("nan")))
        tmp = path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r, default=_json_default) + "\n" for r in rows))
        tmp.replace(path)
        summary[part] = {"rows": len(rows), "cpu_s": round(time.process_time() - c0, 1),
                         "freespace_cpu_ms_per_row": round(1000 * fs_cpu / max(len(seen_ids), 1), 2),
                         "fitness_check_max_abs_diff": worst, "off": bad, "not_regenerated": missing}
        log(f"resignal {part}: {summary[part]}")
    return summary
