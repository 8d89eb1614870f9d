"""What one batch worker does: prepare clouds once, register the pairs of its tasks.

``BatchJob`` is the picklable description every engine ships to its workers (the
resolved registration config and the worker settings); ``BatchWorker`` is built from it
once per worker process: one ``Registrar`` (the coloring network loaded once) and a
cache of prepared clouds (least recently used first out), so a cloud in k pairs of the
worker's tasks is prepared once. A pair's row never depends on which worker ran it, on
whether its clouds came from the cache, or on the engine: the pipeline seeds every
random draw from ``(config.seed, stage)`` and, at one thread per worker, is bit for bit
deterministic (small_gicp's multi-threaded reductions are not, so ``threads`` > 1
gives transforms that agree to ~1e-16, not bit for bit).

Rows (one per pair, JSON-ready)::

    index, id, source, target              the pair (paths as listed, resolved)
    ok, error                              false + a one-line message when the pair failed
    T_target_source                        4x4, null when failed
    p_correct, verdict, confidence, fitness, score, n_hypotheses, passes
    T_init, init_rre_deg, init_rte_m       when the list gives an initial guess: how far the
                                           answer is from it
    T_gt, rre_deg, rte_m, success_normal,  when the list gives ground truth
    success_strict
    metadata                               the list's extra columns
    timings                                prepare_source_s / prepare_target_s (0 when the
                                           cloud was already prepared), register_s, total_s,
                                           cpu_s, reused (per cloud), worker (pid)

``timings`` is the only part that changes between runs.
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from umereg.batch.pairs import BatchPair, cloud_key
from umereg.datasets.base import PointsFile
from umereg.errors import InputError
from umereg.metrics import NORMAL_PRECISION, STRICT_PRECISION, registration_errors


@dataclass(frozen=True)
class BatchJob:
    """Everything a worker needs, picklable: the config (as a dict) and its settings."""

    config: dict[str, Any]
    threads: int = 1  # numba / torch threads per worker
    cache_size: int = 16  # prepared clouds kept per worker, 15-40 MB each (0: no reuse, prepare per pair)
    preset: str = "outdoor"

    def make_worker(self) -> "BatchWorker":
        return BatchWorker(self)

    def error_row(self, pair: BatchPair, message: str) -> dict[str, Any]:
        return error_row(pair, message)

    @staticmethod
    def pair_index(pair: BatchPair) -> int:
        return pair.index

    def fingerprint(self) -> str:
        import hashlib
        import json

        return hashlib.sha1(json.dumps([self.config, self.threads, self.cache_size], sort_keys=True,
                                       default=str).encode()).hexdigest()[:16]


class PrepareFailure:
    """A cloud that could not be prepared (unreadable, too sparse): every pair using it
    gets this message as its error, without trying again."""

    def __init__(self, message: str):
        self.message = message

    def __repr__(self) -> str:
        return f"PrepareFailure({self.message!r})"


def limit_threads(n: int) -> None:
    """Pin a worker process's thread pools to ``n`` threads (call first thing in the
    process: OpenMP reads its variables when torch starts). numba's pool is resized with
    ``numba.set_num_threads``: changing ``NUMBA_NUM_THREADS`` once numba is imported makes
    its next parallel call fail. The in-process worker (``workers=1``) leaves the caller's
    pools alone: the Registrar runs with ``config.n_threads`` = ``threads`` anyway."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(n)
    # spinning OpenMP threads slow every other process on shared cores 10-30x
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import sys

    import numba

    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    torch = sys.modules.get("torch")  # not imported: it reads OMP_NUM_THREADS when it is
    if torch is not None:
        torch.set_num_threads(n)


class BatchWorker:
    """One worker's Registrar and prepared-cloud cache (see the module docstring)."""

    def __init__(self, job: BatchJob):
        from umereg.config import RegistrationConfig
        from umereg.pipeline import Registrar

        self.job = job
        self.config = RegistrationConfig.model_validate(job.config).with_overrides(n_threads=job.threads)
        self.registrar = Registrar(self.config)
        c_src, c_tgt = self.registrar.colorings
        self._one_coloring = c_src is c_tgt
        self.cache: OrderedDict[str, Any] = OrderedDict()

    # ------------------------------------------------------------------ clouds
    def _key(self, cloud: PointsFile, role: str) -> str:
        return cloud_key(cloud) if self._one_coloring else f"{role}:{cloud_key(cloud)}"

    def prepare(self, cloud: PointsFile, role: str = "source") -> Any:
        """The prepared cloud (or a ``PrepareFailure``), made now: no cache involved."""
        from umereg.errors import DegenerateInputError

        try:
            # PointsFile reads the file (every umereg.io format, .pth fragments) and applies its transform
            return self.registrar.prepare(cloud(), name=os.path.basename(cloud.path), role=role)
        except (InputError, DegenerateInputError, OSError, ValueError) as exc:
            return PrepareFailure(f"{type(exc).__name__}: {exc}")
        except Exception as exc:  # noqa: BLE001 - one bad cloud must not stop the batch
            return PrepareFailure(f"{type(exc).__name__} while preparing {cloud.path}: {exc}")

    def cloud(self, cloud: PointsFile, role: str, shared: dict[str, Any] | None = None) -> tuple[Any, float, bool]:
        """``(prepared cloud or PrepareFailure, seconds spent, reused)``."""
        key = self._key(cloud, role)
        if shared and key in shared:
            return shared[key], 0.0, True
        if key in self.cache:
            self.cache.move_to_end(key)
            return self.cache[key], 0.0, True
        t0 = time.perf_counter()
        prepared = self.prepare(cloud, role)
        if self.job.cache_size > 0:
            self.cache[key] = prepared
            while len(self.cache) > self.job.cache_size:
                self.cache.popitem(last=False)
        return prepared, time.perf_counter() - t0, False

    # ------------------------------------------------------------------ pairs
    def run(self, pairs: list[BatchPair], shared: dict[str, Any] | None = None) -> Iterator[dict[str, Any]]:
        """Register ``pairs`` in order, yielding each pair's row as soon as it is done."""
        for pair in pairs:
            yield self.register(pair, shared)

    def register(self, pair: BatchPair, shared: dict[str, Any] | None = None) -> dict[str, Any]:
        from umereg.errors import DegenerateInputError

        t0, c0 = time.perf_counter(), time.process_time()
        row = base_row(pair)
        src, t_src, r_src = self.cloud(pair.source, "source", shared)
        tgt, t_tgt, r_tgt = self.cloud(pair.target, "target", shared)
        t1 = time.perf_counter()
        try:
            for c in (src, tgt):
                if isinstance(c, PrepareFailure):
                    raise _PairError(c.message)
            res = self.registrar.register(src, tgt)
            fill_result(row, res.T_target_source, res.p_correct, res.verdict, res.confidence, res.fitness, res.score,
                        res.n_hypotheses, res.info.get("passes"), pair)
        except _PairError as exc:
            row["error"] = str(exc)
        except (InputError, DegenerateInputError, ValueError) as exc:
            row["error"] = f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # noqa: BLE001 - a crash on one pair is that pair's result
            row["error"] = f"{type(exc).__name__} while registering: {exc}"
        row["timings"] = {"prepare_source_s": t_src, "prepare_target_s": t_tgt, "register_s": time.perf_counter() - t1,
                          "total_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                          "reused": [r_src, r_tgt], "worker": os.getpid()}
        return row


class _PairError(Exception):
    pass


def base_row(pair: BatchPair) -> dict[str, Any]:
    """A pair's row before registration: identity, inputs and a failed answer."""
    row: dict[str, Any] = {"index": pair.index, "id": pair.id, "source": pair.source.path, "target": pair.target.path,
                           "ok": False, "error": None, "T_target_source": None, "p_correct": None, "verdict": "fail"}
    if pair.T_init is not None:
        row["T_init"] = np.asarray(pair.T_init).tolist()
    if pair.T_gt is not None:
        row["T_gt"] = np.asarray(pair.T_gt).tolist()
        row["success_normal"] = row["success_strict"] = False
    if pair.metadata:
        row["metadata"] = pair.metadata
    return row


def fill_result(row: dict[str, Any], T: np.ndarray, p_correct: float, verdict: str, confidence: float, fitness: float,
                score: float, n_hypotheses: int, passes: Any, pair: BatchPair) -> None:
    """Put a registration's answer (and its errors against the list's guess / truth) in ``row``."""
    from umereg.result import _json_float

    T = np.asarray(T, dtype=np.float64)
    row.update(ok=True, T_target_source=T.tolist(), p_correct=_json_float(p_correct), verdict=str(verdict),
               confidence=_json_float(confidence), fitness=_json_float(fitness), score=_json_float(score),
               n_hypotheses=int(n_hypotheses), passes=passes)
    if pair.T_init is not None:
        rre, rte = registration_errors(T, pair.T_init)
        row.update(init_rre_deg=float(rre), init_rte_m=float(rte))
    if pair.T_gt is not None:
        rre, rte = registration_errors(T, pair.T_gt)
        row.update(rre_deg=float(rre), rte_m=float(rte),
                   success_normal=bool(rre <= NORMAL_PRECISION[0] and rte <= NORMAL_PRECISION[1]),
                   success_strict=bool(rre <= STRICT_PRECISION[0] and rte <= STRICT_PRECISION[1]))


def error_row(pair: BatchPair, message: str) -> dict[str, Any]:
    """The row of a pair no worker could finish (its worker died on every try)."""
    row = base_row(pair)
    row["error"] = message
    row["timings"] = {}
    return row
