"""The indoor trust data set: registrations of depth fragments with their signals and labels.

    python -m umereg.training.trust_fit build --preset indoor --part train
    python -m umereg.training.trust_fit build --preset indoor --part val_synth --from-results R1 R2
    python -m umereg.training.trust_fit build --preset indoor --part val_real --from-results R3
    python -m umereg.training.trust_fit fit --preset indoor     # -> src/umereg/weights/trust_indoor.json

Rows go to ``training/trust_indoor/<part>.jsonl`` in the format of
:mod:`umereg.training.trust_data` (signals, passes, label, errors, CPU seconds), built with
the ``indoor`` preset (one thread). The label ``correct`` is 3DMatch's registration
criterion: the RMSE of the source points moved by the answer against the same points
moved by the ground truth is below 0.2 m (:func:`umereg.metrics.rmse_against_truth`);
a negative (two fragments that do not overlap) is wrong whatever comes back.

* ``train``: fragment pairs of the simulated TRAINING scenes (seeds < 900; the
  validation scenes 900-903 are left out) from the scene cache that indoor training
  builds (``runs/train_cache_indoor/indoor_scenes``, ``umereg.training.indoor_data``):
  per scene, pairs of both overlap bands (3DMatch-style > 30 %, 3DLoMatch-style 10-30 %),
  the source turned by a uniform random rotation, and one negative (a fragment of this
  scene against one of another scene).
* ``val_synth``: the held-out lists (``umereg make-benchmark --dataset indoor``, scenes
  >= 1000): their rows are read from finished ``umereg bench`` runs (``--from-results``:
  each ``results.jsonl`` records the pipeline's signals, passes and RMSE; nothing is
  registered again), plus negatives registered here across the lists' scenes.
* ``val_real``: the real 3DMatch pairs, again from a finished bench run, plus real
  negatives: a real fragment mirrored (x -> -x; no rigid motion maps a room onto its
  mirror image) against a real fragment, and a real fragment against a held-out
  simulated one (``cross_domain``).

Training, benchmark and simulation code sit above the pipeline: nothing here is imported
by it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from umereg.training.trust_data import Rows, _Budget, _Prepared, _register

ROWS_DIR = Path("training/trust_indoor")
MODEL_OUT = Path("src/umereg/weights/trust_indoor.json")
SCENE_CACHE = Path("runs/train_cache_indoor/indoor_scenes")
LISTS_ROOT = Path("runs/indoor_lists")
REAL_ROOT = Path("../shared/data/3dmatch")
RMSE_MAX = 0.2  # m: 3DMatch's registration criterion, the label
FIRST_HELD_OUT_SCENE = 900  # scene seeds >= 900 are validation (900-903) or benchmark (>= 1000) scenes


def registrar(weights: str | Path | None = None):
    """The registrar the rows are built with: the indoor preset (its default coloring unless
    ``weights`` names a learned checkpoint), one thread."""
    import warnings

    import umereg
    from umereg.coloring.factory import GeometricFallbackWarning

    over: dict = {"n_threads": 1}
    if weights is not None:
        if not Path(weights).is_file():
            raise FileNotFoundError(f"weights file not found: {weights}")
        over.update({"coloring.kind": "learned", "coloring.weights": str(weights)})
    cfg = umereg.preset("indoor").with_overrides(**over)
    with warnings.catch_warnings():  # the preset's default coloring, whichever ships (the rows record it)
        warnings.simplefilter("ignore", GeometricFallbackWarning)
        return umereg.Registrar(cfg), cfg


def _row(reg, src_prep, tgt_prep, src_points: np.ndarray, T_gt: np.ndarray | None, **row) -> dict:
    """``umereg.training.trust_data._register``'s row, labelled by the RMSE criterion instead
    of normal precision (and the RMSE recorded)."""
    from umereg.metrics import rmse_against_truth

    out = _register(reg, src_prep, tgt_prep, T_gt, **row)
    rmse = None if T_gt is None else float(rmse_against_truth(np.asarray(out["T"]), T_gt, src_points))
    out["rmse"] = rmse
    out["correct"] = row["kind"] == "pair" and rmse is not None and rmse < RMSE_MAX
    return out


def _uniform_rotation(rng: np.random.Generator) -> np.ndarray:
    from umereg.training.indoor_data import quat_matrix, random_rotation

    return quat_matrix(random_rotation(rng))


def training_scenes(cache: Path = SCENE_CACHE) -> list[tuple[int, Path]]:
    """``(scene seed, file)`` of the cached training scenes (seeds below 900), by seed."""
    out = []
    for path in sorted(Path(cache).glob("scene*_*.npz")):
        try:
            seed = int(path.name[len("scene"):].split("_", 1)[0])
        except ValueError:
            continue
        if seed < FIRST_HELD_OUT_SCENE:
            out.append((seed, path))
    return sorted(out)


def build_train(out: Path, n_scenes: int, pairs_per_band: int, seed: int, budget: _Budget, log,
                weights: str | Path | None = None, cache: Path = SCENE_CACHE) -> None:
    """Rows of ``n_scenes`` training scenes: ``pairs_per_band`` pairs of each overlap band and
    one cross-scene negative per scene (see the module docstring)."""
    from umereg.errors import InputError
    from umereg.geometry import invert_T, make_T
    from umereg.training.indoor_data import _load_scene

    scenes = training_scenes(cache)
    if len(scenes) < 2:
        raise InputError(f"need at least 2 cached training scenes under {cache} (found {len(scenes)}): build the "
                         "indoor training cache first (python -m umereg.training.data configs/train_indoor.json)")
    rng = np.random.default_rng(seed)
    chosen = [scenes[k] for k in rng.permutation(len(scenes))[:n_scenes]]
    reg, _ = registrar(weights)
    writer = Rows(out / "train.jsonl")
    for n, (scene, path) in enumerate(chosen):
        if budget.spent():
            log(f"train: CPU budget spent after {n} scenes")
            break
        sd = _load_scene(path, scene)
        frags, T_world, pairs = sd.points, sd.T_world, sd.pairs
        other_scene, other_path = chosen[(n + 1) % len(chosen)] if len(chosen) > 1 else scenes[(n + 1) % len(scenes)]
        prep = _Prepared(reg)
        rs = np.random.default_rng([seed, scene])
        jobs = []
        for band, lo, hi in (("match", 0.3, 1.01), ("lo", 0.1, 0.3)):
            cand = pairs[(pairs[:, 2] > lo) & (pairs[:, 2] <= hi)]
            for i, j, ov in cand[rs.permutation(len(cand))[:pairs_per_band]]:
                jobs.append((band, int(i), int(j), float(ov)))
        for band, i, j, ov in jobs:
            rid = f"scene{scene}/{j}-{i}/{band}"
            R = _uniform_rotation(rs)  # drawn for a done row too: a resumed build turns the rest as one run would
            if rid in writer.done:
                continue
            src = frags[j] @ R.T
            T_gt = invert_T(T_world[i]) @ T_world[j] @ make_T(R.T, np.zeros(3))  # rotated source -> fragment i
            s = prep.get(("src", j, rid), lambda: src, "source")
            t = prep.get(("tgt", i), lambda: frags[i], "target")
            writer.write(_row(reg, s, t, src, T_gt, part="train", rid=rid, kind="pair", neg_type=None,
                              group=f"scene{scene}", meta={"world": scene, "band": band, "overlap": ov,
                                                           "src_fragment": j, "tgt_fragment": i},
                              cpu_prep=prep.take_cpu()))
        rid = f"scene{scene}-vs-scene{other_scene}/negative"
        if rid not in writer.done and other_scene != scene:
            other = _load_scene(other_path, other_scene).points
            a, b = int(rs.integers(len(frags))), int(rs.integers(len(other)))
            src = frags[a] @ _uniform_rotation(rs).T
            s = prep.get(("neg", a, rid), lambda: src, "source")
            t = prep.get(("other", other_scene, b), lambda: other[b], "target")
            writer.write(_row(reg, s, t, src, None, part="train", rid=rid, kind="negative", neg_type="cross_scene",
                              group=f"scene{scene}", meta={"world": scene, "world_tgt": other_scene},
                              cpu_prep=prep.take_cpu()))
        log(f"train: scene {scene} ({n + 1}/{len(chosen)}), {len(writer.done)} rows, {budget.used:.0f} CPU s")


def rows_from_results(results: Iterable[Path], part: str) -> list[dict]:
    """Trust rows of finished ``umereg bench`` runs (``results.jsonl`` files or their
    folders): one per registered pair; a pair the pipeline raised on has no signals and is
    left out."""
    from umereg.errors import InputError

    rows = []
    for path in results:
        path = Path(path)
        f = path / "results.jsonl" if path.is_dir() else path
        if not f.is_file():
            raise InputError(f"no bench results at {f}")
        for line in f.read_text().splitlines():
            if not line.strip():
                continue
            r = json.loads(line)
            info = (r.get("extras") or {}).get("info") or {}
            if "signals" not in info:  # the pipeline raised on it: nothing to learn from
                continue
            rmse = r.get("rmse_m")
            meta = r.get("metadata") or {}
            world = meta.get("scene", r["id"].split("/", 1)[0])
            rows.append({
                "part": part, "id": r["id"], "kind": "pair", "neg_type": None, "group": str(world),
                "correct": bool(rmse is not None and rmse < RMSE_MAX), "rre": r.get("rre_deg"), "rte": r.get("rte_m"),
                "rmse": rmse, "passes": int(info.get("passes", 1)), "confidence": float(r["extras"]["confidence"]),
                "fitness": float(r["extras"].get("fitness", float("nan"))), "signals": info["signals"],
                "meta": {"world": world, "from": str(f), "overlap": meta.get("overlap")},
                "cpu_s": round(sum((info.get("cpu_times") or {}).values()), 3), "T": r.get("T_est"),
            })
    return rows


def _import(writer: Rows, rows: list[dict], log, part: str) -> None:
    n = 0
    for r in rows:
        if r["id"] not in writer.done:
            writer.write(r)
            n += 1
    log(f"{part}: {n} rows imported ({sum(r['correct'] for r in rows)} right of {len(rows)})")


def build_val_synth(out: Path, results: list[Path], n_negatives: int, seed: int, budget: _Budget, log,
                    weights: str | Path | None = None, lists_root: Path = LISTS_ROOT) -> None:
    """Held-out rows: the bench runs ``results`` imported, and ``n_negatives`` fragments of
    one held-out scene against fragments of another, registered here."""
    from umereg.datasets.threedmatch import load_3dmatch
    from umereg.errors import InputError

    writer = Rows(out / "val_synth.jsonl")
    _import(writer, rows_from_results(results, "val_synth"), log, "val_synth")
    if n_negatives <= 0:
        return
    if not (Path(lists_root) / "lists.json").is_file():
        raise InputError(f"no indoor lists in {lists_root} (umereg make-benchmark --dataset indoor --root ...)")
    frags: dict[str, dict[str, object]] = {}  # scene -> frame -> loader of the fragment
    for bench in ("3DMatch", "3DLoMatch"):
        for pair in load_3dmatch(lists_root, lists_root, benchmark=bench):
            scene = pair.metadata["scene"]
            frags.setdefault(scene, {})
            frags[scene][f"{pair.metadata['source_frame']}"] = pair.load_source
            frags[scene][f"{pair.metadata['target_frame']}"] = pair.load_target
    scenes = sorted(frags)
    if len(scenes) < 2:
        raise InputError(f"the lists in {lists_root} hold {len(scenes)} scene(s): negatives need two")
    reg, _ = registrar(weights)
    prep = _Prepared(reg)
    rng = np.random.default_rng(seed)
    for k in range(n_negatives):
        if budget.spent():
            log(f"val_synth: CPU budget spent after {k} negatives")
            break
        a, b = rng.choice(len(scenes), 2, replace=False)
        fa = sorted(frags[scenes[a]])[int(rng.integers(len(frags[scenes[a]])))]
        fb = sorted(frags[scenes[b]])[int(rng.integers(len(frags[scenes[b]])))]
        rid = f"{scenes[a]}/{fa}-vs-{scenes[b]}/{fb}/negative{k}"
        if rid in writer.done:
            continue
        src = frags[scenes[a]][fa]() @ _uniform_rotation(rng).T
        s = prep.get(("neg", rid), lambda: src, "source")
        t = prep.get((scenes[b], fb), frags[scenes[b]][fb], "target")
        writer.write(_row(reg, s, t, src, None, part="val_synth", rid=rid, kind="negative", neg_type="cross_scene",
                          group=scenes[a], meta={"world": scenes[a], "world_tgt": scenes[b]}, cpu_prep=prep.take_cpu()))
    log(f"val_synth: {len(writer.done)} rows, {budget.used:.0f} CPU s")


def build_val_real(out: Path, results: list[Path], seed: int, budget: _Budget, log, weights: str | Path | None = None,
                   real_root: Path = REAL_ROOT, lists_root: Path = LISTS_ROOT, n_turns: int = 2) -> None:
    """Real rows: the bench run(s) ``results`` on the real 3DMatch pairs imported, and the
    real negatives (mirrored, cross-domain), each fragment under ``n_turns`` random rotations."""
    from umereg.errors import InputError
    from umereg.io import read_points

    writer = Rows(out / "val_real.jsonl")
    _import(writer, rows_from_results(results, "val_real"), log, "val_real")
    real = sorted(Path(real_root).glob("*.ply"))
    if len(real) < 2:
        raise InputError(f"need at least 2 real fragments (.ply) under {real_root}, found {len(real)}")
    synth = sorted((Path(lists_root)).glob("sim-scene-*/*.ply"))
    reg, _ = registrar(weights)
    prep = _Prepared(reg)
    rng = np.random.default_rng(seed)
    jobs = []
    for k, f in enumerate(real):
        g = real[(k + 1) % len(real)]
        jobs += [(f"{f.stem}-mirrored-vs-{g.stem}/{m}", "mirrored", f, g, True) for m in range(n_turns)]
        if synth:
            h = synth[int(rng.integers(len(synth)))]
            jobs += [(f"{f.stem}-vs-{h.parent.name}-{h.stem}/{m}", "cross_domain", f, h, False) for m in range(n_turns)]
    for rid, neg_type, f, g, mirror in jobs:
        if budget.spent():
            log("val_real: CPU budget spent")
            break
        R = _uniform_rotation(rng)
        if rid in writer.done:
            continue
        src = read_points(f)
        if mirror:
            src = src * np.array([-1.0, 1.0, 1.0])
        src = src @ R.T
        s = prep.get(("neg", rid), lambda: src, "source")
        t = prep.get(("tgt", str(g)), lambda: read_points(g), "target")
        writer.write(_row(reg, s, t, src, None, part="val_real", rid=rid, kind="negative", neg_type=neg_type,
                          group=f.stem, meta={"world": f.stem, "target": g.name}, cpu_prep=prep.take_cpu()))
    log(f"val_real: {len(writer.done)} rows, {budget.used:.0f} CPU s")
