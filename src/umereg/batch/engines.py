"""Engines that run a batch's tasks: ``local`` (processes on this machine) and ``ray``.

Both run the same tasks with the same worker code and hand every finished row to
``on_row`` as it arrives (any order; the runner writes the list order). A *job* says
what a worker does (``EngineJob``): ``umereg.batch.worker.BatchJob`` registers pairs
with prepared-cloud reuse (``umereg batch``), ``umereg.benchmarks.runner.BenchJob`` runs
a benchmark method on pairs (``umereg bench``). A worker that dies (killed, out of memory, a crash in native code) costs only
its unfinished pairs: they run again on a fresh worker, up to ``max_retries`` times,
after which they come back as error rows - so every pair yields exactly one row.

* ``LocalEngine(workers)``: ``workers`` spawned processes (one in-process worker for
  ``workers=1``), each with its own prepared-cloud cache; a free worker gets the pending
  task that shares the most clouds with what it holds. Rows stream back one by one.
* ``RayEngine(address)``: Ray tasks (``umereg[ray]``). Without an address it starts a
  local Ray instance (``num_cpus`` = ``workers``); with one it joins that cluster.
  Clouds used by more than one task are prepared once, as their own Ray tasks, and
  reach every task that needs them through the object store; the rest are prepared in
  the task. Ray retries a task whose worker died; each Ray worker process keeps one
  ``BatchWorker`` (network, cache) for the tasks it runs.
"""

from __future__ import annotations

import bisect
import multiprocessing as mp
import os
import queue
import time
import traceback
from typing import Any, Callable, Iterator, Protocol

from umereg.batch.pairs import cloud_key
from umereg.batch.plan import Task, shared_clouds
from umereg.batch.worker import limit_threads
from umereg.errors import InputError

OnRow = Callable[[dict[str, Any]], None]
ENGINES = ("local", "ray")


class EngineWorker(Protocol):
    def run(self, pairs: list, shared: dict[str, Any] | None = None) -> Iterator[dict[str, Any]]: ...

    def prepare(self, cloud: Any, role: str) -> Any: ...


class EngineJob(Protocol):
    """What an engine needs of a job (picklable: it travels to every worker)."""

    threads: int  # threads per worker
    cache_size: int  # 0: no prepared clouds shared between tasks

    def make_worker(self) -> EngineWorker: ...

    def error_row(self, pair: Any, message: str) -> dict[str, Any]: ...

    def pair_index(self, pair: Any) -> int: ...

    def fingerprint(self) -> str: ...


def make_engine(name: str, workers: int, address: str | None = None, max_retries: int = 2):
    name = name.strip().lower()
    if name == "local":
        if address:
            raise InputError("--address is for --engine ray")
        return LocalEngine(workers, max_retries=max_retries)
    if name == "ray":
        return RayEngine(workers, address=address, max_retries=max_retries)
    raise InputError(f"unknown engine {name!r}; choose one of {', '.join(ENGINES)}")


def _retry(job: EngineJob, task: Task, done: set[int], max_retries: int, why: str, on_row: OnRow) -> list[Task]:
    """The tasks that rerun ``task``'s unfinished pairs after its worker died (or their
    error rows, after ``max_retries`` deaths). A task that died on its retry is split
    into single pairs, so one pair that kills its worker cannot take others with it."""
    left = [p for p in task.pairs if job.pair_index(p) not in done]
    if not left:
        return []
    attempt = task.attempt + 1
    if attempt <= max_retries:
        if attempt >= 2 and len(left) > 1:
            return [Task(task.id, [p], attempt, task.clouds) for p in left]
        return [Task(task.id, left, attempt, task.clouds)]
    for p in left:
        on_row(job.error_row(p, f"worker died on every one of {attempt} tries ({why})"))
    return []


# ============================================================================ local


def _local_worker(wid: int, job: EngineJob, inbox: Any, outbox: Any) -> None:  # pragma: no cover - subprocess
    limit_threads(job.threads)
    try:
        worker = job.make_worker()
    except BaseException:  # noqa: BLE001
        outbox.put(("fatal", wid, None, traceback.format_exc(limit=8)))
        return
    outbox.put(("ready", wid, None, os.getpid()))
    while True:
        msg = inbox.get()
        if msg is None:
            return
        task_id, pairs = msg
        try:
            for row in worker.run(pairs):
                outbox.put(("row", wid, task_id, row))
        except BaseException:  # noqa: BLE001 - reported; the pairs left get error rows
            outbox.put(("task_error", wid, task_id, traceback.format_exc(limit=8)))
        outbox.put(("done", wid, task_id, None))


class LocalEngine:
    """Worker processes on this machine (see the module docstring)."""

    name = "local"

    def __init__(self, workers: int = 1, max_retries: int = 2, start_timeout_s: float = 600.0):
        if int(workers) < 1:
            raise InputError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.max_retries = int(max_retries)
        self.start_timeout_s = float(start_timeout_s)
        self.pids: list[int] = []  # worker pids, for tests and the summary

    def run(self, job: EngineJob, tasks: list[Task], on_row: OnRow) -> dict[str, Any]:
        if self.workers == 1 or len(tasks) <= 1:
            return self._run_inline(job, tasks, on_row)
        return self._run_pool(job, tasks, on_row)

    def _run_inline(self, job: EngineJob, tasks: list[Task], on_row: OnRow) -> dict[str, Any]:
        worker = job.make_worker()
        self.pids = [os.getpid()]
        for t in tasks:
            for row in worker.run(t.pairs):
                on_row(row)
        return {"workers": 1, "restarts": 0}

    def _run_pool(self, job: EngineJob, tasks: list[Task], on_row: OnRow) -> dict[str, Any]:
        ctx = mp.get_context("spawn")
        outbox = ctx.Queue()
        procs: dict[int, Any] = {}
        inboxes: dict[int, Any] = {}
        busy: dict[int, Task] = {}  # worker id -> task
        done_in: dict[int, set[int]] = {}  # task id -> pair indices whose rows arrived
        holds: dict[int, list[str]] = {}  # clouds each worker has prepared (most recent last)
        ready: set[int] = set()
        pending = sorted(tasks, key=lambda t: t.id)  # in plan (locality) order
        pending_ids = [t.id for t in pending]
        retries: list[Task] = []  # unfinished pairs of a dead worker's task: first out
        restarts = 0
        next_wid = 0
        n = min(self.workers, len(tasks))

        def start() -> None:
            nonlocal next_wid
            wid = next_wid
            next_wid += 1
            inboxes[wid] = ctx.Queue()
            p = ctx.Process(target=_local_worker, args=(wid, job, inboxes[wid], outbox), daemon=True,
                            name=f"umereg-batch-{wid}")
            p.start()
            procs[wid] = p
            holds[wid] = []

        first_picks = [0]  # how many workers took their first task
        last: dict[int, int] = {}  # worker id -> id of the last task it took

        def take(wid: int) -> Task:
            """The next task for ``wid``: a retry first; a fresh worker starts at its own share
            of the locality-ordered list (so the workers walk apart through it instead of all
            preparing the same clouds); else the task sharing the most clouds with what the
            worker holds among the few after its last one and the first few pending."""
            if retries:
                return retries.pop(0)
            if wid not in last:
                k = first_picks[0]
                first_picks[0] += 1
                i = min(len(pending) - 1, k * len(pending) // max(1, n)) if k < n else 0
            else:
                have = set(holds[wid])
                j = bisect.bisect_left(pending_ids, last[wid] + 1)
                near = list(range(j, min(j + 4, len(pending)))) + list(range(min(4, len(pending))))
                i = max(near, key=lambda q: (len(pending[q].clouds & have), q >= j, -q))
            pending_ids.pop(i)
            return pending.pop(i)

        def assign(wid: int) -> None:
            if not pending and not retries:
                return
            task = take(wid)
            last[wid] = task.id
            busy[wid] = task
            done_in.setdefault(task.id, set())
            inboxes[wid].put((task.id, task.pairs))
            cap = max(job.cache_size, 1)
            holds[wid] = ([k for k in holds[wid] if k not in task.clouds] + sorted(task.clouds))[-cap:]

        def finished(task: Task) -> bool:
            return all(job.pair_index(p) in done_in.get(task.id, ()) for p in task.pairs)

        def handle(msg: tuple) -> None:
            kind, wid, task_id, payload = msg
            if kind == "ready":
                ready.add(wid)
                self.pids.append(int(payload))
                assign(wid)
            elif kind == "row":
                done_in.setdefault(task_id, set()).add(int(payload["index"]))
                on_row(payload)
            elif kind == "task_error":
                task = busy.get(wid)
                if task is not None:
                    for p in task.pairs:
                        if job.pair_index(p) not in done_in.setdefault(task.id, set()):
                            done_in[task.id].add(job.pair_index(p))
                            on_row(job.error_row(p, f"worker error: {payload.strip().splitlines()[-1]}"))
            elif kind == "done":
                busy.pop(wid, None)
                assign(wid)
            elif kind == "fatal":
                raise RuntimeError(f"a batch worker could not start:\n{payload}")

        def drain() -> None:
            while True:
                try:
                    handle(outbox.get_nowait())
                except queue.Empty:
                    return

        try:
            for _ in range(n):
                start()
            t_start = time.monotonic()
            while pending or retries or busy:
                try:
                    handle(outbox.get(timeout=0.25))
                    continue
                except queue.Empty:
                    pass
                if not ready and time.monotonic() - t_start > self.start_timeout_s:
                    raise RuntimeError(f"no batch worker started within {self.start_timeout_s:.0f} s")
                for wid, p in list(procs.items()):
                    if p.exitcode is None:
                        continue
                    drain()  # rows it sent before dying still count
                    task = busy.pop(wid, None)
                    procs.pop(wid)
                    ready.discard(wid)
                    if task is None and not (pending or retries):
                        continue
                    restarts += 1
                    if task is not None and not finished(task):
                        why = f"exit code {p.exitcode}"
                        retries[:0] = _retry(job, task, done_in.get(task.id, set()), self.max_retries, why, on_row)
                    if (pending or retries) and restarts > self.max_retries * max(1, len(tasks)) + n:
                        raise RuntimeError("batch workers keep dying; see the rows' errors")
                    if pending or retries or busy:
                        start()
            return {"workers": n, "restarts": restarts}
        finally:
            for wid, q in inboxes.items():
                if procs.get(wid) is not None and procs[wid].exitcode is None:
                    try:
                        q.put(None)
                    except (OSError, ValueError):  # pragma: no cover
                        pass
            deadline = time.monotonic() + 5.0
            for p in procs.values():
                p.join(max(0.0, deadline - time.monotonic()))
                if p.exitcode is None:
                    p.terminate()
                    p.join(2.0)


# ============================================================================ ray

_RAY_WORKERS: dict[str, EngineWorker] = {}  # per Ray worker process: the worker of the latest job


def _ray_worker(job: EngineJob) -> EngineWorker:
    key = job.fingerprint()
    w = _RAY_WORKERS.get(key)
    if w is None:
        limit_threads(job.threads)
        _RAY_WORKERS.clear()
        w = _RAY_WORKERS[key] = job.make_worker()
    return w


def _ray_prepare(job: EngineJob, cloud: Any, role: str) -> tuple[Any, float]:  # pragma: no cover - Ray worker
    """The prepared cloud and the CPU seconds it took (two objects: the driver fetches
    only the small one)."""
    c0 = time.process_time()
    prepared = _ray_worker(job).prepare(cloud, role)
    return prepared, time.process_time() - c0


def _ray_run(job: EngineJob, pairs: list, keys: list[str], *prepared: Any) -> list[dict[str, Any]]:  # pragma: no cover
    worker = _ray_worker(job)
    shared = dict(zip(keys, prepared))
    return list(worker.run(pairs, shared))


def import_ray():
    try:
        import ray
    except ImportError:
        raise InputError("--engine ray needs Ray: pip install 'umereg[ray]'") from None
    return ray


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast on a cluster address nothing listens at (``ray.init`` retries forever)."""
    import socket

    if address.strip().lower() in ("auto", "local"):
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"Ray cluster address must be HOST:PORT, ray://HOST:PORT or auto, got {address!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise InputError(f"cannot reach the Ray cluster at {address}: {exc}") from None


class RayEngine:
    """Ray tasks on a local instance or a cluster (see the module docstring)."""

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None, max_retries: int = 2,
                 init_kwargs: dict[str, Any] | None = None):
        self.workers = workers
        self.address = address
        self.max_retries = int(max_retries)
        self.init_kwargs = dict(init_kwargs or {})
        self._started = False

    def connect(self):
        ray = import_ray()
        if ray.is_initialized():
            return ray
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "runtime_env": {"env_vars": {"OMP_WAIT_POLICY": "PASSIVE"}}, **self.init_kwargs}
        if self.address:
            _check_reachable(self.address)
            kwargs["address"] = self.address
        else:
            kwargs["num_cpus"] = self.workers or os.cpu_count() or 1
        try:
            ray.init(**kwargs)
        except (ConnectionError, TimeoutError, RuntimeError, ValueError) as exc:
            where = self.address or "a local instance"
            raise InputError(f"cannot start or reach the Ray cluster ({where}): {exc}") from None
        self._started = True
        return ray

    def shutdown(self) -> None:
        if self._started:
            import_ray().shutdown()
            self._started = False

    def run(self, job: EngineJob, tasks: list[Task], on_row: OnRow) -> dict[str, Any]:
        ray = self.connect()
        try:
            return self._run(ray, job, tasks, on_row)
        finally:
            self.shutdown()

    def _run(self, ray, job: EngineJob, tasks: list[Task], on_row: OnRow) -> dict[str, Any]:
        from ray.exceptions import RayError

        cpus = int(ray.cluster_resources().get("CPU", 1))
        prep = ray.remote(_ray_prepare).options(num_cpus=job.threads, max_retries=self.max_retries, num_returns=2)
        run = ray.remote(_ray_run).options(num_cpus=job.threads, max_retries=self.max_retries, retry_exceptions=False)
        uses = shared_clouds(tasks) if job.cache_size > 0 else {}
        refs: dict[str, Any] = {}  # shared cloud key -> ObjectRef of its prepared cloud
        left = dict(uses)  # tasks still to finish per shared cloud (the ref is dropped at 0)
        in_flight: dict[Any, Task] = {}
        queue_ = list(tasks)
        window = max(2, 2 * cpus)
        prepared = 0
        prep_cpu: list[Any] = []  # refs of the CPU seconds of each shared preparation

        def submit(task: Task) -> None:
            nonlocal prepared
            keys = []
            for p in task.pairs if uses else ():
                for cloud, role in ((p.source, "source"), (p.target, "target")):
                    k = cloud_key(cloud)
                    if k in uses and k not in keys:
                        if k not in refs:
                            refs[k], cpu_ref = prep.remote(job, cloud, role)
                            prep_cpu.append(cpu_ref)
                            prepared += 1
                        keys.append(k)
            in_flight[run.remote(job, task.pairs, keys, *[refs[k] for k in keys])] = task

        def release(task: Task) -> None:
            for k in task.clouds:
                if k in left:
                    left[k] -= 1
                    if left[k] <= 0:
                        refs.pop(k, None)

        while queue_ or in_flight:
            while queue_ and len(in_flight) < window:
                submit(queue_.pop(0))
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in ready:
                task = in_flight.pop(ref)
                try:
                    rows = ray.get(ref)
                except RayError as exc:
                    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    for p in task.pairs:
                        on_row(job.error_row(p, f"Ray task failed after {self.max_retries} retries: {msg}"))
                    release(task)
                    continue
                for row in rows:
                    on_row(row)
                release(task)
        try:
            cpu = float(sum(ray.get(prep_cpu))) if prep_cpu else 0.0
        except RayError:  # pragma: no cover - a preparation whose every try died
            cpu = float("nan")
        return {"workers": cpus, "shared_clouds": len(uses), "shared_prepared": prepared, "shared_prepare_cpu_s": cpu}
