"""Short measured sweeps of training options (``python -m umereg.training.sweep``).

Each option runs ``steps`` optimiser steps from the same initial weights on the same pairs
in the same order (the run's first pairs, or those from ``--start-step`` on: a later
epoch's re-augmented ones), so the options differ only in the setting swept; it reports
the mean training loss over the last half of the steps, its paired difference to the
first option, and the measured wall and CPU seconds per step (median of the steps, and
the loop's wall time over its steps, which counts work a step leaves to a background
thread, such as ``prefetch``, where it slows the next step down).

    python -m umereg.training.sweep configs/train_outdoor_hard.json --steps 120 \
        --option lr=1e-4 --option lr=3e-4 --option lr=1e-3 --out runs/sweep_lr.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def run_option(cfg, steps: int, overrides: dict, log=print, start_step: int = 0) -> dict:
    from umereg.training.train import Trainer

    c = cfg.model_copy(deep=True)
    for k, v in overrides.items():
        setattr(c, k, v)
    c.steps = start_step + steps
    c.validation.every = 0
    c.state_dir = None
    c.data.generate_in_background = False
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(c, Path(tmp) / "run", progress=False, log_fn=lambda m: None, background=False)
        tr._t_session = time.time()
        tr.step = start_step  # the weights stay the initial ones: only the pairs are a later epoch's
        recs = []
        w0, p0 = time.perf_counter(), time.process_time()
        while tr.step < start_step + steps:
            c0 = time.process_time()
            rec = tr.train_step()
            if rec is not None:
                rec["cpu_s"] = time.process_time() - c0
                recs.append(rec)
        wall, cpu = time.perf_counter() - w0, time.process_time() - p0
        tr.pairs.close()
        tr.data.close()
    totals = np.array([r["total"] for r in recs])
    half = len(totals) // 2
    log(f"{overrides}: last-half loss {totals[half:].mean():.3f}, {np.median([r['step_s'] for r in recs]):.2f} s/step")
    return {"overrides": overrides, "steps": steps, "loss": totals.tolist(),
            "pair": [r["pair"] for r in recs],
            "last_half_loss": float(totals[half:].mean()),
            "median_step_s": float(np.median([r["step_s"] for r in recs])),
            "median_cpu_s": float(np.median([r["cpu_s"] for r in recs])),
            "wall_per_step": wall / steps, "cpu_per_step": cpu / steps, "start_step": start_step}


def main(argv: list[str] | None = None) -> int:
    from umereg.training.config import load_train_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--start-step", type=int, default=0,
                    help="take the pairs of steps START.. (a later epoch: re-augmented), from the same weights")
    ap.add_argument("--option", action="append", required=True,
                    help="comma-separated top-level overrides, e.g. lr=3e-4 or bf16=on (JSON values)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    cfg = load_train_config(a.config)
    results = []
    for opt in a.option:
        ov = {}
        for kv in opt.split(","):
            k, v = kv.split("=", 1)
            try:
                ov[k] = json.loads(v)
            except json.JSONDecodeError:
                ov[k] = v
        results.append(run_option(cfg, a.steps, ov, start_step=a.start_step))
        base = np.array(results[0]["loss"])
        cur = np.array(results[-1]["loss"])
        n = min(len(base), len(cur))
        diff = cur[n // 2 : n] - base[n // 2 : n]
        results[-1]["paired_diff_vs_first"] = float(diff.mean())
        results[-1]["paired_diff_sem"] = float(diff.std(ddof=1) / np.sqrt(max(1, len(diff)))) if len(diff) > 1 else None
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(results, indent=1))
    for r in results:
        print(f"{r['overrides']}: loss {r['last_half_loss']:.3f} (paired diff {r['paired_diff_vs_first']:+.3f}"
              f" +- {r['paired_diff_sem'] or 0:.3f}), {r['median_step_s']:.2f} s / {r['median_cpu_s']:.2f} CPU-s per step"
              f" (median); loop {r['wall_per_step']:.2f} s / {r['cpu_per_step']:.2f} CPU-s per step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
