"""Benchmarks: problem-set builders, the fixed synthetic benchmark, the runner and reports.

* ``builders`` — KITTI / RotKITTI / LoKITTI / consecutive lists from a KITTI-layout
  dataset with poses (``umereg make-benchmark``).
* ``synthetic`` — the fixed, cached synthetic benchmark (held-out worlds and sensors).
* ``methods`` — the registry of methods (``umereg``, ``fpfh-ransac``, ``identity``).
* ``runner`` — ``run_benchmark`` (resumable JSONL, parallel workers) and ``compare_runs``.
* ``summary`` / ``plots`` — ``summary.json``, tables, the CRE CDF and RRE/RTE scatter.

This package imports the pipeline; the pipeline never imports it.
"""

from umereg.benchmarks.methods import METHODS, Method, get_method, register_method
from umereg.benchmarks.runner import compare_runs, evaluate_pair, load_results, load_run, open_benchmark, run_benchmark
from umereg.benchmarks.summary import summarize

__all__ = [
    "METHODS",
    "Method",
    "compare_runs",
    "evaluate_pair",
    "get_method",
    "load_results",
    "load_run",
    "open_benchmark",
    "register_method",
    "run_benchmark",
    "summarize",
]
