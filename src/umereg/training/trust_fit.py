"""Build the trust data set and fit ``umereg.trust`` (issue "Answers you can trust").

    python -m umereg.training.trust_fit build --part train      # simulated training worlds
    python -m umereg.training.trust_fit build --part val_synth  # held-out synthetic lists (worlds >= 1000)
    python -m umereg.training.trust_fit build --part val_real   # real KITTI pairs (../shared/data/kitti)
    python -m umereg.training.trust_fit fit                     # -> src/umereg/weights/trust_outdoor.json

``build`` registers pairs with ``umereg.Registrar`` (each cloud prepared once, one
thread) and appends one JSON row per registration to ``training/trust/<part>.jsonl``:
the pipeline's ``info["signals"]`` and ``info["passes"]``, the errors against the ground
truth and the label ``correct`` (RRE <= 1.5 deg and RTE <= 0.6 m). A rerun skips rows
already written, and stops (between groups) once ``--cpu-budget`` CPU seconds are spent.
``fit`` reads only those rows: it never registers, so it can be redone at no cost.

Rows (``kind``):

* ``pair``: a registration problem with an overlap (it may fail: a wrong answer);
* ``negative``: two clouds that do not overlap - any answer is wrong (``neg_type``):
  ``cross_world`` (a source from one simulated world, a target from another),
  ``same_world_far`` (> 120 m apart in one world; the training clouds are cropped to
  45 m, so they share nothing), ``cross_sequence`` / ``same_sequence_far`` (the same on
  the held-out lists), and on real KITTI, whose seven frames all lie within 12 m of each
  other (no real pair is far enough apart): ``cropped`` (the part of one scan more than
  22 m ahead of frame 0 against the part of another behind frame 0), ``mirrored`` (a
  scan mirrored left-right, y -> -y, against a real scan: no rigid motion maps a street to
  its mirror image) and ``cross_domain`` (a real scan against a held-out simulated one).

Data of each part:

* ``train``: cached simulated pairs of TRAINING worlds (``runs/train_cache_hard``, SEM
  points already, so registered with ``sem.method = voxel``; worlds < 900, the val worlds
  900-903 left out), in groups of two pairs from each of three worlds: the six pairs,
  then negatives among the group's clouds. The absolute poses of a cached pair (for the
  same-world distance) are re-derived from its spec exactly as ``simulate_pair`` draws
  them and checked against the cached ground truth.
* ``val_synth``: pairs drawn from the held-out lists ``kitti``, ``rotkitti`` and
  ``lokitti`` (synthetic_v1, worlds 1000-1002, held-out sensors), registered from the raw
  scans with the default outdoor preset, plus negatives among the clouds of each group.
* ``val_real``: the 21 real pairs of ``pairs.txt`` as given and each with a random yaw
  of its source, plus the real negatives above.

``fit`` standardises the features of ``umereg.trust.FEATURES`` (or ``--features``), fits
an L2-regularised logistic regression on ``train`` (lambda by 5-fold cross-validation
grouped by world), picks the thresholds on the cross-validated training predictions and
reports AUROC, ECE (10 bins), the reliability diagram and the accepted shares at the
``ok`` threshold on the held-out parts.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import sys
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


def _registrar(voxel_sem: bool):
    import umereg

    over = {"n_threads": 1}
    if voxel_sem:
        over["sem.method"] = "voxel"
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


def build_train(out: Path, n_groups: int, seed: int, budget: _Budget, log, raw: bool = True) -> None:
    """``train`` (raw simulated scans, full pipeline) or ``train_sem`` (cached SEM points)."""
    from umereg.geometry import invert_T

    part = "train" if raw else "train_sem"
    rows = Rows(out / f"{part}.jsonl")
    reg, _ = _registrar(voxel_sem=not raw)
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


def build_val_synth(out: Path, n_pairs: int, seed: int, budget: _Budget, log, group_size: int = 8) -> None:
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
    reg, _ = _registrar(voxel_sem=False)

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
        picks = [c for c in cands if c[0] == "same_sequence_far"][:2]
        picks += [c for c in cands if c[0] == "cross_sequence"][: 4 - len(picks)]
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


def build_val_real(out: Path, seed: int, budget: _Budget, log, kitti_root: Path = KITTI_ROOT) -> None:
    from umereg.benchmarks.synthetic import open_synthetic
    from umereg.datasets.base import read_points_file
    from umereg.datasets.kitti import read_pairs_table
    from umereg.geometry import invert_T, make_T, rotation_z, transform_points

    rows = Rows(out / "val_real.jsonl")
    table = read_pairs_table(kitti_root / "pairs.txt")
    scan = lambda seq, f: read_points_file(kitti_root / "sequences" / seq / "velodyne" / f"{f}.bin")  # noqa: E731
    reg, _ = _registrar(voxel_sem=False)
    prep = _Prepared(reg)
    rng = np.random.default_rng([seed, 0x4EA1])
    yaws = rng.uniform(-180.0, 180.0, len(table))

    def do(rid, s, t, T, kind, neg_type, meta):
        if rid in rows.done:
            return
        row = _register(reg, s, t, T, part="val_real", rid=rid, kind=kind, neg_type=neg_type, group="real",
                        meta=meta, cpu_prep=prep.take_cpu())
        rows.write(row)
        log(f"val_real {rid}: rre {row['rre'] if row['rre'] is None else round(row['rre'], 2)} "
            f"fit {row['signals']['fitness@0.2']:.3f} agree {row['signals']['agreement']:.1f} ok {row['correct']} "
            f"passes {row['passes']} cpu {row['cpu_s']:.1f} (total {budget.used:.0f})")

    for k, (seq, a, b, T) in enumerate(table):
        if budget.spent():
            return log(f"val_real: CPU budget spent ({budget.used:.0f} s)")
        s = prep.get(("s", seq, a), lambda: scan(seq, a), "source")
        t = prep.get(("t", seq, b), lambda: scan(seq, b), "target")
        do(f"pair/{seq}/{a}-{b}", s, t, T, "pair", None, {"variant": "as_given", "distance_m": float(np.linalg.norm(T[:3, 3]))})
    for k, (seq, a, b, T) in enumerate(table):
        if budget.spent():
            return log(f"val_real: CPU budget spent ({budget.used:.0f} s)")
        Y = make_T(rotation_z(float(yaws[k])), np.zeros(3))
        rid = f"pair/{seq}/{a}-{b}/yaw{yaws[k]:.1f}"
        if rid in rows.done:
            continue
        c0 = time.process_time()
        s = reg.prepare(transform_points(Y, scan(seq, a)), name=f"{a}yaw", role="source")  # one use: not kept
        prep.pending_cpu += time.process_time() - c0
        t = prep.get(("t", seq, b), lambda: scan(seq, b), "target")
        do(rid, s, t, T @ invert_T(Y), "pair", None, {"variant": "random_yaw", "yaw_deg": float(yaws[k]),
                                                        "distance_m": float(np.linalg.norm(T[:3, 3]))})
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
        if budget.spent():
            return log(f"val_real: CPU budget spent ({budget.used:.0f} s)")
        # even rows: ahead-crop source vs behind-crop target; odd rows the other way round
        sa, sb = (True, False) if i % 2 == 0 else (False, True)
        s = prep.get(("crop", fa, sa), lambda: crop(fa, sa), "source")
        t = prep.get(("crop", fb, sb), lambda: crop(fb, sb), "target")
        T = invert_T(to0[fb]) @ to0[fa]
        do(f"neg/cropped/{fa}{'ahead' if sa else 'behind'}/{fb}{'ahead' if sb else 'behind'}", s, t, T, "negative",
           "cropped", {"source": fa, "target": fb, "source_part": "x0 > 22 m" if sa else "x0 < 0 m",
                       "target_part": "x0 > 22 m" if sb else "x0 < 0 m", "gap_m": 22.0})
    M = np.diag([1.0, -1.0, 1.0, 1.0])
    for fa, fb in (("000001", "000000"), ("000015", "000000"), ("000004", "000002"), ("000000", "000005")):
        if budget.spent():
            return log(f"val_real: CPU budget spent ({budget.used:.0f} s)")
        s = prep.get(("mirror", fa), lambda: transform_points(M, scan(seq, fa)), "source")
        t = prep.get(("t", seq, fb), lambda: scan(seq, fb), "target")
        do(f"neg/mirrored/{fa}/{fb}", s, t, None, "negative", "mirrored", {"source": f"{fa} mirrored y->-y", "target": fb})
    syn = open_synthetic("kitti")
    sp = [syn[0], syn[len(syn) // 2]]
    for i, (fa, fb) in enumerate((("000015", None), (None, "000000"), ("000002", None), (None, "000004"))):
        if budget.spent():
            return log(f"val_real: CPU budget spent ({budget.used:.0f} s)")
        sy = sp[i // 2]
        if fa is not None:
            s = prep.get(("s", seq, fa), lambda: scan(seq, fa), "source")
            t = prep.get(("syn_t", sy.id), sy.load_target, "target")
            rid, meta = f"neg/cross_domain/{fa}/synthetic:{sy.id}", {"source": fa, "target": f"synthetic_v1 kitti {sy.id}"}
        else:
            s = prep.get(("syn_s", sy.id), sy.load_source, "source")
            t = prep.get(("t", seq, fb), lambda: scan(seq, fb), "target")
            rid, meta = f"neg/cross_domain/synthetic:{sy.id}/{fb}", {"source": f"synthetic_v1 kitti {sy.id}", "target": fb}
        do(rid, s, t, None, "negative", "cross_domain", meta)


# =========================================================================== fit


def design(rows: list[dict], names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    from umereg.trust import features

    X = np.array([[features(r["signals"], r["passes"], None, names)[n] for n in names] for r in rows], dtype=np.float64)
    y = np.array([1.0 if r["correct"] else 0.0 for r in rows])
    return X, y


# The direction each feature may act in (the fit bounds its coefficient's sign), so that
# p_correct can only rise with the evidence: more points on each other, sharper, more
# hypotheses agreeing, a larger score lead; less ICP motion, no second pass.
SIGNS = {"logit_fitness": 1, "logit_fitness_reverse": 1, "logit_sharpness": 1, "inlier_rmse_rel": -1,
         "agreement": 1, "score_margin": 1, "log_icp_move_deg": -1, "log_icp_move_m": -1, "second_pass": -1}


def fit_logistic(X: np.ndarray, y: np.ndarray, lam: float, signs: list[int] | None = None, balanced: bool = False
                 ) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """L2-regularised logistic regression on standardised features (intercept unpenalised):
    minimises sum_i c_i logloss_i + lam/2 ||w||^2, each w_i >= 0 / <= 0 where ``signs``
    says +1 / -1 (0: free). ``balanced``: c_i = n / (2 n_class(i)), i.e. right and wrong
    answers weigh the same in all (p_correct for even prior odds); else c_i = 1.
    Returns (w, b, mean, scale)."""
    from scipy.optimize import minimize

    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 1e-9] = 1.0
    Z = (X - mean) / scale
    n, d = Z.shape
    if balanced:
        n1 = max(float(y.sum()), 1.0)
        n0 = max(float(n - y.sum()), 1.0)
        c = np.where(y == 1, n / (2 * n1), n / (2 * n0))
    else:
        c = np.ones(n)

    def f(theta):
        w, b = theta[:d], theta[d]
        z = Z @ w + b
        # log(1 + e^z) - y z, stably
        loss = np.sum(c * (np.logaddexp(0.0, z) - y * z)) + 0.5 * lam * w @ w
        p = 1.0 / (1.0 + np.exp(-z))
        g = np.concatenate([Z.T @ (c * (p - y)) + lam * w, [np.sum(c * (p - y))]])
        return loss, g

    signs = list(signs) if signs is not None else [0] * d
    bounds = [(0.0, None) if sg > 0 else (None, 0.0) if sg < 0 else (None, None) for sg in signs] + [(None, None)]
    res = minimize(f, np.zeros(d + 1), jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": 5000})
    return res.x[:d], float(res.x[d]), mean, scale


def predict(X: np.ndarray, w: np.ndarray, b: float, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    z = ((X - mean) / scale) @ w + b
    return 1.0 / (1.0 + np.exp(-z))


def cv_predict(X: np.ndarray, y: np.ndarray, groups: np.ndarray, lam: float, k: int = 5, seed: int = 0,
               signs: list[int] | None = None, balanced: bool = False) -> np.ndarray:
    """Out-of-fold probabilities, folds by group (a world's pairs and negatives stay together)."""
    ug = np.unique(groups)
    rng = np.random.default_rng(seed)
    fold_of = {g: i % k for i, g in enumerate(rng.permutation(ug))}
    folds = np.array([fold_of[g] for g in groups])
    p = np.zeros(len(y))
    for i in range(k):
        te = folds == i
        if not te.any():
            continue
        w, b, m, s = fit_logistic(X[~te], y[~te], lam, signs, balanced)
        p[te] = predict(X[te], w, b, m, s)
    return p


def auroc(p: np.ndarray, y: np.ndarray) -> float:
    """Probability that a random right answer outranks a random wrong one (ties count half)."""
    from scipy.stats import rankdata

    pos, neg = y == 1, y == 0
    if not pos.any() or not neg.any():
        return float("nan")
    r = rankdata(p)
    return float((r[pos].sum() - pos.sum() * (pos.sum() + 1) / 2) / (pos.sum() * neg.sum()))


def ece(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error, equal-width bins on [0, 1]: sum_b n_b/n |mean(y_b) - mean(p_b)|."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    total = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            total += m.sum() / len(p) * abs(y[m].mean() - p[m].mean())
    return float(total)


def clopper_pearson(k: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    from scipy.stats import beta

    if n == 0:
        return float("nan"), float("nan")
    lo = 0.0 if k == 0 else float(beta.ppf(alpha / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - alpha / 2, k + 1, n - k))
    return lo, hi


def accepted(p: np.ndarray, y: np.ndarray, t: float) -> dict:
    wrong, right = y == 0, y == 1
    kw, kr = int((p[wrong] >= t).sum()), int((p[right] >= t).sum())
    nw, nr = int(wrong.sum()), int(right.sum())
    return {"wrong_accepted": kw, "wrong": nw, "wrong_accepted_share": kw / nw if nw else float("nan"),
            "wrong_accepted_ci95": clopper_pearson(kw, nw),
            "right_accepted": kr, "right": nr, "right_accepted_share": kr / nr if nr else float("nan"),
            "right_accepted_ci95": clopper_pearson(kr, nr)}


def choose_thresholds(p: np.ndarray, y: np.ndarray, max_wrong: float = 0.01, max_right_failed: float = 0.01) -> dict:
    """``ok``: the lowest threshold accepting at most ``max_wrong`` of the wrong answers;
    ``fail``: the highest one below which at most ``max_right_failed`` of the right ones fall
    (both on the given - cross-validated training - probabilities, rounded to 0.01)."""
    wrong, right = np.sort(p[y == 0])[::-1], np.sort(p[y == 1])
    k = int(math.floor(max_wrong * len(wrong)))  # wrong answers that may be accepted
    t_ok = float(wrong[k]) + 1e-9 if k < len(wrong) else 0.0  # accept strictly above the (k+1)-th highest wrong
    t_ok = math.ceil(t_ok * 100) / 100
    j = int(math.floor(max_right_failed * len(right)))
    t_fail = float(right[j]) if j < len(right) else 1.0
    t_fail = math.floor(t_fail * 100) / 100
    t_fail = min(t_fail, t_ok)
    return {"ok": min(t_ok, 1.0), "fail": max(t_fail, 0.0)}


def reliability_plot(sets: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str, bins: int = 10,
                     thresholds: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, (ax, axh) = plt.subplots(2, 1, figsize=(5.2, 6.4), gridspec_kw={"height_ratios": [3, 1]}, sharex=True)
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    edges = np.linspace(0, 1, bins + 1)
    for (name, (p, y)), mk in zip(sets.items(), "osD^v"):
        idx = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
        xs, ys, ns = [], [], []
        for b in range(bins):
            m = idx == b
            if m.any():
                xs.append(p[m].mean())
                ys.append(y[m].mean())
                ns.append(m.sum())
        line, = ax.plot(xs, ys, lw=1.0, label=f"{name} (n={len(p)}, ECE {ece(p, y, bins):.3f})")
        ax.scatter(xs, ys, s=[12 + 6 * n for n in ns], marker=mk, color=line.get_color(), alpha=0.8)
        axh.hist(p, bins=edges, histtype="step", lw=1.2, label=name)
    for name, t in (thresholds or {}).items():
        if isinstance(t, (int, float)):
            for a in (ax, axh):
                a.axvline(t, color="grey", lw=0.8, ls=":")
            ax.text(t, 0.02, f" {name}", fontsize=7, color="grey", rotation=90, va="bottom", ha="right")
    ax.set_ylabel("share right (1.5 deg, 0.6 m)")
    ax.set_title(title + "\nmarker area ~ answers in the bin", fontsize=9)
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    axh.set_xlabel("p_correct (10 equal-width bins)")
    axh.set_ylabel("answers")
    axh.set_yscale("log")
    axh.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


CURVE = (0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99)


def _metrics(p: np.ndarray, y: np.ndarray, thresholds: dict, rows: list[dict] | None = None) -> dict:
    verdict = np.where(p >= thresholds["ok"], "ok", np.where(p < thresholds["fail"], "fail", "uncertain"))
    by_kind = {}
    if rows is not None:
        kinds = np.array([r["neg_type"] or ("pair_right" if r["correct"] else "pair_wrong") for r in rows])
        for k in sorted(set(kinds)):
            m = kinds == k
            by_kind[k] = {"n": int(m.sum()), "p_min": float(p[m].min()), "p_median": float(np.median(p[m])),
                          "p_max": float(p[m].max())}
    wrong, right = p[y == 0], p[y == 1]
    # post hoc, for information: the lowest threshold accepting no wrong answer of this set
    t0 = float(wrong.max()) + 1e-9 if len(wrong) else 0.0
    return {"by_kind": by_kind,
            "curve": [{"t": t, "wrong_accepted": int((wrong >= t).sum()), "right_accepted": int((right >= t).sum())}
                      for t in CURVE],
            "post_hoc_zero_wrong": {"t": t0, "right_accepted_share": float((right >= t0).mean()) if len(right) else None},
            **{"n": int(len(y)), "right": int(y.sum()), "wrong": int((1 - y).sum()), "auroc": auroc(p, y),
            "ece10": ece(p, y), "brier": float(np.mean((p - y) ** 2)), "at_ok": accepted(p, y, thresholds["ok"]),
            "verdicts": {v: {"right": int(((verdict == v) & (y == 1)).sum()), "wrong": int(((verdict == v) & (y == 0)).sum())}
                         for v in ("ok", "uncertain", "fail")}}}


def fit_command(args) -> dict:
    from umereg.trust import FEATURES, TrustModel

    rows_dir = Path(args.rows)
    train_parts = args.train.split(",")
    train = load_rows([rows_dir / f"{p}.jsonl" for p in train_parts])
    if not train:
        raise SystemExit(f"no training rows under {rows_dir} (run `build --part train` first)")
    names = tuple(args.features.split(",")) if args.features else tuple(FEATURES)
    X, y = design(train, names)
    groups = np.array([str(r["meta"].get("world", r["meta"].get("world_src"))) for r in train])
    signs = [SIGNS.get(n, 0) for n in names] if not args.free_signs else None
    balanced = not args.unbalanced
    cw = np.where(y == 1, len(y) / (2 * y.sum()), len(y) / (2 * (len(y) - y.sum()))) if balanced else np.ones(len(y))
    lams = [0.01, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0]
    cv = {}
    for lam in lams:
        pc = np.clip(cv_predict(X, y, groups, lam, signs=signs, balanced=balanced), 1e-6, 1 - 1e-6)
        cv[lam] = float(-np.mean(cw * (y * np.log(pc) + (1 - y) * np.log(1 - pc))))
    lam = args.lam if args.lam is not None else min(cv, key=cv.get)
    p_cv = cv_predict(X, y, groups, lam, signs=signs, balanced=balanced)
    w, b, mean, scale = fit_logistic(X, y, lam, signs, balanced)
    thresholds = choose_thresholds(p_cv, y)
    model = {
        "format": "umereg.trust/1", "preset": "outdoor", "model": "logistic regression on standardised features, L2, coefficient signs bounded (see signs)",
        "signs": [SIGNS.get(n, 0) for n in names] if signs else None,
        "label": "RRE <= 1.5 deg and RTE <= 0.6 m (negatives: always wrong)",
        "prior": "even odds (right and wrong training answers weighted to equal totals)" if balanced else
                 "the training mix's share of right answers",
        "features": list(names), "coef": [float(v) for v in w], "intercept": b,
        "mean": [float(v) for v in mean], "scale": [float(v) for v in scale],
        "thresholds": {**thresholds, "rule": "ok: p >= ok; fail: p < fail; else uncertain. ok = lowest threshold "
                                              "accepting <= 1 % of the wrong answers, fail = highest leaving <= 1 % of "
                                              "the right ones below it, both on 5-fold (by world) cross-validated "
                                              "training predictions"},
        "scales": {"max_correspondence": 0.2, "agree_rre_deg": 5.0, "agree_rte_m": 2.0},
    }
    TrustModel.from_dict(model)  # validate before writing
    report = {"train_cv": _metrics(p_cv, y, thresholds, train), "lambda": lam, "cv_logloss": {str(k): v for k, v in cv.items()}}
    sets = {"train (5-fold CV)": (p_cv, y)}
    tm = TrustModel.from_dict(model)
    for part in ("val_synth", "val_real"):
        rows = load_rows([rows_dir / f"{part}.jsonl"])
        if not rows:
            continue
        pv = np.array([tm.probability(r["signals"], r["passes"]) for r in rows])
        yv = np.array([1.0 if r["correct"] else 0.0 for r in rows])
        report[part] = _metrics(pv, yv, thresholds, rows)
        sets[{"val_synth": "held-out synthetic", "val_real": "real KITTI"}[part]] = (pv, yv)
    if len(sets) == 3:
        pa = np.concatenate([sets["held-out synthetic"][0], sets["real KITTI"][0]])
        ya = np.concatenate([sets["held-out synthetic"][1], sets["real KITTI"][1]])
        report["val_all"] = _metrics(pa, ya, thresholds)
    counts = {}
    for part in PARTS:
        rows = load_rows([rows_dir / f"{part}.jsonl"])
        c: dict[str, int] = {}
        for r in rows:
            key = "pair_right" if r["kind"] == "pair" and r["correct"] else "pair_wrong" if r["kind"] == "pair" \
                else f"negative_{r['neg_type']}"
            c[key] = c.get(key, 0) + 1
        c["cpu_s"] = round(sum(r.get("cpu_s", 0.0) for r in rows), 1)
        counts[part] = c
    model["provenance"] = {
        "date": _dt.date.today().isoformat(),
        "command": "python -m umereg.training.trust_fit fit " + " ".join(args.argv),
        "data": {"train": ", ".join(f"{rows_dir}/{p}.jsonl" for p in train_parts) +
                          " (train: raw scans simulated in training worlds < 900, full outdoor pipeline; train_sem: "
                          f"cached SEM points of {CACHE_DIR}, sem.method=voxel)",
                 "held_out": f"{rows_dir}/val_synth.jsonl (synthetic_v1 kitti/rotkitti/lokitti, worlds >= 1000), "
                             f"{rows_dir}/val_real.jsonl (real KITTI 00, pairs.txt)"},
        "fitted_on": train_parts, "counts": counts, "lambda": lam,
        "train_cv": {k: report["train_cv"][k] for k in ("auroc", "ece10", "n")},
        "held_out": {part: {k: report[part][k] for k in ("auroc", "ece10", "n")} for part in ("val_synth", "val_real")
                     if part in report},
    }
    report["counts"] = counts
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(model, indent=1) + "\n")
    (rows_dir / "report.json").write_text(json.dumps(report, indent=1, default=_json_default) + "\n")
    if args.plot:
        reliability_plot(sets, Path(args.plot), f"p_correct reliability (features: {len(names)}, lambda {lam:g})",
                         thresholds={k: thresholds[k] for k in ("ok", "fail")})
    return report


def _summary(report: dict) -> str:
    lines = []
    for part in ("train_cv", "val_synth", "val_real", "val_all"):
        if part not in report:
            continue
        r = report[part]
        a = r["at_ok"]
        lines.append(f"{part:10s} n {r['n']:4d} (right {r['right']}, wrong {r['wrong']})  AUROC {r['auroc']:.4f}  "
                     f"ECE {r['ece10']:.4f}  at ok: wrong accepted {a['wrong_accepted']}/{a['wrong']} "
                     f"({100 * a['wrong_accepted_share']:.1f} %), right accepted {a['right_accepted']}/{a['right']} "
                     f"({100 * a['right_accepted_share']:.1f} %)  verdicts {r['verdicts']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m umereg.training.trust_fit", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="register pairs and append rows to training/trust/<part>.jsonl")
    b.add_argument("--part", choices=PARTS, required=True)
    b.add_argument("--out", default=str(ROWS_DIR))
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--groups", type=int, default=12, help="train: groups of 6 pairs + 4 negatives")
    b.add_argument("--pairs", type=int, default=40, help="val_synth: pairs from the held-out lists")
    b.add_argument("--cpu-budget", type=float, default=0.0, help="stop (between groups) after this many CPU s (0: none)")
    f = sub.add_parser("fit", help="fit the logistic regression on the rows and report")
    f.add_argument("--rows", default=str(ROWS_DIR))
    f.add_argument("--train", default="train", help="comma-separated parts to fit on (train, train_sem)")
    f.add_argument("--out", default=str(MODEL_OUT))
    f.add_argument("--features", default=None, help="comma-separated names of umereg.trust.FEATURES (default: all)")
    f.add_argument("--lam", type=float, default=None, help="L2 weight (default: by grouped 5-fold CV)")
    f.add_argument("--plot", default="docs/img/trust_reliability.png")
    f.add_argument("--free-signs", action="store_true", help="do not bound the coefficients' signs (SIGNS)")
    f.add_argument("--unbalanced", action="store_true",
                   help="weigh every row the same (default: right and wrong answers weigh the same in all, i.e. "
                        "p_correct for even prior odds)")
    args = ap.parse_args(argv)
    args.argv = argv[1:]
    if args.cmd == "build":
        import torch

        torch.set_num_threads(1)
        log = lambda msg: print(msg, flush=True)  # noqa: E731
        budget = _Budget(args.cpu_budget)
        out = Path(args.out)
        if args.part in ("train", "train_sem"):
            build_train(out, args.groups, args.seed, budget, log, raw=args.part == "train")
        elif args.part == "val_synth":
            build_val_synth(out, args.pairs, args.seed, budget, log)
        else:
            build_val_real(out, args.seed, budget, log)
        log(f"{args.part}: done, {budget.used:.0f} CPU s")
        return 0
    report = fit_command(args)
    print(_summary(report))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
