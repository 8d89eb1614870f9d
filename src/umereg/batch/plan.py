"""Grouping the pairs of a batch into tasks that share clouds.

A task is a run of pairs one worker registers in a row, preparing each of their clouds
once. Pairs are ordered so that pairs sharing clouds sit together (by the first
appearance of their earlier cloud, then of their later one: a sequence's pairs
``(i, i+1) .. (i, i+k)`` fall into one run), then cut into tasks of ``task_size`` pairs.
The engines add affinity on top (the local engine hands a free worker the pending task
whose clouds it already holds; Ray passes clouds used by several tasks through its
object store), so a cloud is rarely prepared twice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from umereg.batch.pairs import BatchPair, cloud_key


@dataclass
class Task:
    """Pairs for one worker, in the order it registers them."""

    id: int
    pairs: list[BatchPair]
    attempt: int = 0  # how many times a worker died while running this task's pairs
    clouds: frozenset[str] | None = None  # None: the clouds of its pairs (BatchPair); a job without shared clouds passes frozenset()

    def __post_init__(self) -> None:
        if self.clouds is None:
            self.clouds = frozenset(k for p in self.pairs for k in (cloud_key(p.source), cloud_key(p.target)))


def default_task_size(n_pairs: int, n_workers: int) -> int:
    """Enough tasks to keep every worker busy to the end (about 4 per worker), at most 64
    pairs each (a crash then repeats little), at least 1."""
    return max(1, min(64, math.ceil(n_pairs / max(1, 4 * n_workers))))


def plan_tasks(pairs: list[BatchPair], task_size: int) -> list[Task]:
    """``pairs`` ordered for cloud sharing, cut into tasks of ``task_size`` pairs."""
    if task_size < 1:
        raise ValueError(f"task_size must be >= 1, got {task_size}")
    first: dict[str, int] = {}
    for p in pairs:
        for k in (cloud_key(p.source), cloud_key(p.target)):
            first.setdefault(k, len(first))

    def locality(p: BatchPair) -> tuple[int, int, int]:
        a, b = first[cloud_key(p.source)], first[cloud_key(p.target)]
        return (min(a, b), max(a, b), p.index)

    ordered = sorted(pairs, key=locality)
    return [Task(i, ordered[s : s + task_size]) for i, s in enumerate(range(0, len(ordered), task_size))]


def shared_clouds(tasks: list[Task]) -> dict[str, int]:
    """Clouds used by more than one task, with the number of tasks using each."""
    count: dict[str, int] = {}
    for t in tasks:
        for k in t.clouds:
            count[k] = count.get(k, 0) + 1
    return {k: n for k, n in count.items() if n > 1}
