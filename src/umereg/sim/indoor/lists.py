"""Fixed synthetic 3DMatch-style and 3DLoMatch-style benchmark lists (held-out rooms).

    umereg make-benchmark --dataset indoor [--root ROOT]
    python -m umereg.sim.indoor.lists ROOT [--scenes 1000,1001,1002,1003] [--fragments 12]

writes, for each scene seed ``s`` (held-out: training scenes use seeds below 1000)::

    ROOT/sim-scene-<s>/cloud_bin_K.ply            the fragments (once, shared by both lists)
    ROOT/3DMatch/sim-scene-<s>/gt.log             pairs with overlap > 30 %
    ROOT/3DMatch/sim-scene-<s>/gt_overlap.log
    ROOT/3DLoMatch/sim-scene-<s>/gt.log           pairs with 10 % < overlap <= 30 %
    ROOT/3DLoMatch/sim-scene-<s>/gt_overlap.log
    ROOT/lists.json                               seeds, counts, the command

so that ``umereg bench --dataset 3dmatch --root ROOT --benchmark 3DMatch`` (or
``3DLoMatch``) runs them like the real benchmark. Deterministic in the seeds: the same
command gives the same lists.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from umereg.errors import InputError

HELD_OUT_SCENES = (1000, 1001, 1002, 1003)
LISTS = {"3DMatch": (0.3, 1.0), "3DLoMatch": (0.1, 0.3)}


def build_indoor_lists(root: str | Path, scene_seeds=HELD_OUT_SCENES, n_fragments: int = 12,
                       progress: bool = True) -> dict:
    """Simulate the scenes and write both lists under ``root`` (module docstring)."""
    from umereg.io import write_ply
    from umereg.sim.indoor.pairs import fragment_pairs, make_scene_fragments
    from umereg.sim.indoor.writer import write_gt_log, write_gt_overlap

    if n_fragments < 2:
        raise InputError(f"n_fragments must be at least 2, got {n_fragments}")
    root = Path(root)
    counts: dict[str, dict[str, int]] = {name: {} for name in LISTS}
    t0 = time.perf_counter()
    for s in scene_seeds:
        name = f"sim-scene-{int(s)}"
        sf = make_scene_fragments(int(s), n_fragments)
        (root / name).mkdir(parents=True, exist_ok=True)
        for fr in sf.fragments:
            write_ply(root / name / f"cloud_bin_{fr.index}.ply", fr.points.astype(np.float32))
        every = fragment_pairs(sf, 0.0, 1.0)
        for lst, (lo, hi) in LISTS.items():
            pairs = [p for p in every if lo < p.overlap <= hi]
            d = root / lst / name
            d.mkdir(parents=True, exist_ok=True)
            write_gt_log(d / "gt.log", pairs, len(sf.fragments))
            write_gt_overlap(d / "gt_overlap.log", pairs)
            counts[lst][name] = len(pairs)
        if progress:
            print(f"{name}: {len(sf.fragments)} fragments, " + ", ".join(
                f"{lst} {counts[lst][name]} pairs" for lst in LISTS) + f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    info = {"scene_seeds": [int(s) for s in scene_seeds], "n_fragments": int(n_fragments),
            "lists": {lst: {"overlap": list(LISTS[lst]), "pairs": counts[lst], "total": sum(counts[lst].values())}
                      for lst in LISTS},
            "seconds": round(time.perf_counter() - t0, 1),
            "command": f"python -m umereg.sim.indoor.lists {root} --scenes "
                       f"{','.join(str(int(s)) for s in scene_seeds)} --fragments {n_fragments}"}
    (root / "lists.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description="Write the synthetic 3DMatch / 3DLoMatch-style lists.")
    ap.add_argument("root", type=Path)
    ap.add_argument("--scenes", default=",".join(map(str, HELD_OUT_SCENES)))
    ap.add_argument("--fragments", type=int, default=12)
    a = ap.parse_args(argv)
    try:
        seeds = [int(v) for v in a.scenes.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"--scenes expects comma-separated integers, got {a.scenes!r}") from None
    return build_indoor_lists(a.root, seeds, a.fragments)


if __name__ == "__main__":  # pragma: no cover
    main()
