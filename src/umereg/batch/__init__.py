"""Many pairs: ``umereg batch`` on this machine or a Ray cluster.

* ``load_batch_pairs`` - pair lists (CSV / JSONL / KITTI tables / any list ``bench`` reads)
  with optional initial guesses and ground truth;
* ``run_batch`` - every pair once, one JSONL row each, resumable, each cloud prepared
  once per worker;
* engines ``local`` (processes) and ``ray`` (``umereg[ray]``), same tasks, same rows.

Sits on top of the pipeline (``umereg.pipeline.Registrar``); no stage imports it.
"""

from umereg.batch.pairs import BatchPair, load_batch_pairs
from umereg.batch.runner import read_rows, run_batch

__all__ = ["BatchPair", "load_batch_pairs", "read_rows", "run_batch"]
