"""``run_batch``: register every pair of a list, resumably, on a chosen engine.

An output folder holds

* ``config.json`` - the resolved registration config, the batch settings, the list and
  the versions. A rerun into the same folder with a different registration config is
  refused (``restart=True`` discards the old rows); engine, workers and task size may
  change between runs: they do not change the rows.
* ``rows.jsonl`` - one row per pair (``umereg.batch.worker``). Rows are appended as pairs
  finish (flushed line by line), so a crash or Ctrl-C loses nothing finished and a rerun
  registers only the pairs without a row; when every pair has its row the file is
  rewritten in list order (atomically: a temporary file, then a rename).
* ``summary.json`` - counts, verdicts, recall against the ground truth when the list
  has it, throughput (pairs per minute, prepared clouds per pair, CPU seconds).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from umereg.batch.engines import make_engine
from umereg.batch.pairs import BatchPair, cloud_key
from umereg.batch.plan import default_task_size, plan_tasks
from umereg.batch.worker import BatchJob
from umereg.errors import InputError

ROWS_FILE = "rows.jsonl"
CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The JSON objects of a JSONL file, one a line (a line cut short by a crash is skipped)."""
    path = Path(path)
    out = []
    if path.is_file():
        for line in path.read_text().splitlines():
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict):
                out.append(rec)
    return out


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a batch's ``rows.jsonl``."""
    return [r for r in read_jsonl(path) if "index" in r]


def _cut_partial_line(path: Path) -> None:
    """Drop a last line without its newline (a write cut short), so appends start clean."""
    if not path.is_file() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if data.endswith(b"\n"):
        return
    cut = data.rfind(b"\n") + 1
    with open(path, "r+b") as fh:
        fh.truncate(cut)


_BRIEF = ("index", "id", "ok", "error", "verdict", "success_normal", "success_strict", "rre_deg", "rte_m")


def _brief(row: dict[str, Any]) -> dict[str, Any]:
    """The fields of a row the summary and the progress bar read."""
    out = {k: row[k] for k in _BRIEF if k in row}
    t = row.get("timings") or {}
    out["timings"] = {k: t[k] for k in ("reused", "cpu_s", "register_s") if k in t}
    return out


def _identity(cfg: dict[str, Any]) -> Any:
    return {"registration": cfg.get("registration"), "pairs": cfg.get("pairs", {}).get("fingerprint")}


def _pairs_fingerprint(pairs: list[BatchPair]) -> str:
    import hashlib

    h = hashlib.sha1()
    for p in pairs:
        h.update(f"{p.index}|{p.id}|{cloud_key(p.source)}|{cloud_key(p.target)}\n".encode())
    return h.hexdigest()[:16]


def run_batch(
    pairs: list[BatchPair],
    out_dir: str | Path,
    config: Any = None,
    *,
    engine: str = "local",
    workers: int | None = None,
    threads_per_worker: int = 1,
    address: str | None = None,
    reuse: bool = True,
    cache_size: int = 16,
    task_size: int | None = None,
    max_retries: int = 2,
    restart: bool = False,
    progress: bool = True,
    list_info: dict[str, Any] | None = None,
    console: Any = None,
) -> dict[str, Any]:
    """Register ``pairs`` into ``out_dir`` (see the module docstring); returns the summary.

    ``config``: a ``RegistrationConfig`` (default: the outdoor preset). ``workers``:
    processes (local; default: the cores / ``threads_per_worker``) or the CPUs of a local
    Ray instance. ``reuse=False`` prepares both clouds for every pair (for comparison).
    """
    from umereg import __version__
    from umereg.config import RegistrationConfig, preset

    cfg = config if config is not None else preset("outdoor")
    if not isinstance(cfg, RegistrationConfig):
        raise InputError("config must be a RegistrationConfig")
    if not pairs:
        raise InputError("no pairs to register")
    if threads_per_worker < 1:
        raise InputError(f"threads per worker must be >= 1, got {threads_per_worker}")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = int(workers) if workers else max(1, cores // threads_per_worker)
    if workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    task_size = int(task_size) if task_size else default_task_size(len(pairs), workers)
    if task_size < 1:
        raise InputError(f"task size must be >= 1, got {task_size}")
    eng = make_engine(engine, workers, address=address, max_retries=max_retries)
    job = BatchJob(config=cfg.model_dump(mode="json"), threads=int(threads_per_worker),
                   cache_size=int(cache_size) if reuse else 0, preset=cfg.preset)

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create {out}: {exc}") from None
    run_cfg = {
        "registration": job.config,
        "batch": {"engine": eng.name, "workers": workers, "threads_per_worker": threads_per_worker,
                  "address": address, "reuse": reuse, "cache_size": job.cache_size, "task_size": task_size,
                  "max_retries": max_retries},
        "pairs": {"n": len(pairs), "fingerprint": _pairs_fingerprint(pairs), **(list_info or {})},
        "umereg_version": __version__,
    }
    cfg_path, rows_path = out / CONFIG_FILE, out / ROWS_FILE
    if restart:
        for f in (rows_path, out / SUMMARY_FILE):
            f.unlink(missing_ok=True)
    elif rows_path.is_file() and cfg_path.is_file():
        try:
            old = json.loads(cfg_path.read_text())
        except json.JSONDecodeError:
            old = {}
        if _identity(old) != _identity(run_cfg):
            raise InputError(f"{out} holds rows of another pair list or registration config; "
                             "use another --out or pass --restart to discard them")
    cfg_path.write_text(json.dumps(run_cfg, indent=2) + "\n")

    _cut_partial_line(rows_path)
    # rows stay on disk: in memory only each row's place in the file and the few fields the
    # summary reads, so a list of 10^6 pairs does not need 10^6 rows in memory
    where: dict[int, tuple[int, int]] = {}  # pair index -> (byte offset, length) in rows.jsonl
    brief: dict[int, dict[str, Any]] = {}
    if rows_path.is_file():
        with open(rows_path, "rb") as fh:
            off = 0
            for line in fh:
                try:
                    row = json.loads(line)
                    i = int(row["index"])
                except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                    row, i = None, -1
                if row is not None and 0 <= i < len(pairs) and i not in where:
                    where[i], brief[i] = (off, len(line)), _brief(row)
                off += len(line)
    todo = [p for p in pairs if p.index not in where]
    n_before = len(where)
    tasks = plan_tasks(todo, task_size) if todo else []

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    console = console or Console(stderr=True)
    new: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    engine_info: dict[str, Any] = {}

    def status() -> str:
        ok = sum(1 for r in new if r.get("verdict") == "ok")
        err = sum(1 for r in new if not r.get("ok"))
        s = f"{ok} ok, {err} errors"
        if any("success_normal" in r for r in new):
            s += f", RR {100 * np.mean([bool(r.get('success_normal')) for r in new]):.0f}%"
        return s

    with open(rows_path, "ab") as fh, Progress(
        TextColumn("[bold]batch[/] {task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.fields[status]}"),
        console=console, disable=not progress, transient=False,
    ) as bar:
        bar_task = bar.add_task(f"{eng.name} x{workers}", total=len(todo),
                                status=f"{n_before} done before" if n_before else "")

        def on_row(row: dict[str, Any]) -> None:
            i = int(row["index"])
            if i in where:  # a retried task's pair that had already come back
                return
            line = (json.dumps(row) + "\n").encode()
            where[i] = (fh.tell(), len(line))
            fh.write(line)
            fh.flush()
            brief[i] = _brief(row)
            new.append(brief[i])
            bar.update(bar_task, advance=1, status=status())

        if tasks:
            engine_info = eng.run(job, tasks, on_row) or {}
    wall = time.perf_counter() - t0

    missing = [p.index for p in pairs if p.index not in where]
    if missing:  # pragma: no cover - the engines guarantee a row per pair
        raise RuntimeError(f"{len(missing)} pairs have no row (first: {missing[:5]})")
    tmp = rows_path.with_suffix(".jsonl.tmp")
    with open(rows_path, "rb") as src, open(tmp, "wb") as dst:
        for p in pairs:
            off, n = where[p.index]
            src.seek(off)
            dst.write(src.read(n))
    os.replace(tmp, rows_path)
    rows = [brief[p.index] for p in pairs]
    summary = summarize_rows(rows, new, wall, workers, eng.name, engine_info, n_before)
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def summarize_rows(rows: list[dict[str, Any]], new: list[dict[str, Any]], wall_s: float, workers: int, engine: str,
                   engine_info: dict[str, Any], n_before: int) -> dict[str, Any]:
    """Counts, verdicts, recall (when the list has ground truth) and throughput."""
    verdicts: dict[str, int] = {}
    for r in rows:
        verdicts[str(r.get("verdict"))] = verdicts.get(str(r.get("verdict")), 0) + 1
    out: dict[str, Any] = {
        "n_pairs": len(rows), "n_registered": sum(1 for r in rows if r.get("ok")),
        "n_errors": sum(1 for r in rows if not r.get("ok")), "verdicts": verdicts,
        "n_new": len(new), "n_resumed": n_before,
        "first_errors": [f"{r.get('id')}: {r.get('error')}" for r in rows if not r.get("ok")][:5],
    }
    gt = [r for r in rows if "success_normal" in r]
    if gt:
        out["with_ground_truth"] = len(gt)
        out["rr_normal"] = float(np.mean([bool(r["success_normal"]) for r in gt]))
        out["rr_strict"] = float(np.mean([bool(r["success_strict"]) for r in gt]))
        ok = [r for r in gt if r.get("verdict") == "ok"]
        out["accepted_ok"] = len(ok)
        out["accepted_ok_wrong"] = sum(1 for r in ok if not r["success_normal"])
        rre = [r["rre_deg"] for r in gt if r.get("rre_deg") is not None]
        rte = [r["rte_m"] for r in gt if r.get("rte_m") is not None]
        if rre:
            out["median_rre_deg"], out["median_rte_m"] = float(np.median(rre)), float(np.median(rte))
    tim = [r.get("timings") or {} for r in new]
    # clouds prepared inside the pairs' tasks, plus those Ray prepared once as their own tasks
    n_prep = sum(1 for t in tim for used in t.get("reused", []) if not used) + engine_info.get("shared_prepared", 0)
    out["throughput"] = {
        "engine": engine, "workers": engine_info.get("workers", workers), "wall_s": wall_s,
        "pairs_per_min": 60.0 * len(new) / wall_s if new and wall_s > 0 else None,
        "cpu_s_in_workers": float(sum(t.get("cpu_s", 0.0) for t in tim)) + engine_info.get("shared_prepare_cpu_s", 0.0),
        "clouds_prepared": n_prep, "clouds_prepared_per_pair": n_prep / len(new) if new else None,
        "median_register_s": float(np.median([t["register_s"] for t in tim if "register_s" in t])) if tim else None,
        **{k: v for k, v in engine_info.items() if k != "workers"},
    }
    return out


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """A few human lines about a summary (what the CLI prints)."""
    th = summary["throughput"]
    lines = [f"{summary['n_pairs']} pairs: {summary['n_registered']} registered, {summary['n_errors']} errors; "
             f"verdicts " + ", ".join(f"{k} {v}" for k, v in sorted(summary["verdicts"].items()))]
    for e in summary.get("first_errors", []):
        lines.append(f"  error: {e}")
    if "rr_normal" in summary:
        lines.append(f"against the list's ground truth ({summary['with_ground_truth']} pairs): RR normal "
                     f"{100 * summary['rr_normal']:.1f} %, strict {100 * summary['rr_strict']:.1f} %; accepted as ok "
                     f"{summary['accepted_ok']} ({summary['accepted_ok_wrong']} of them wrong)")
    if summary["n_new"]:
        lines.append(f"{summary['n_new']} new in {th['wall_s']:.1f} s on {th['engine']} x{th['workers']}: "
                     f"{th['pairs_per_min']:.1f} pairs/min, {th['clouds_prepared_per_pair']:.2f} clouds prepared per pair"
                     + (f", {summary['n_resumed']} resumed" if summary["n_resumed"] else ""))
    else:
        lines.append(f"nothing new: all {summary['n_resumed']} rows were already there")
    return lines
