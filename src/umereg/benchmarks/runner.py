"""The benchmark runner: a method over a pair dataset, resumable, in parallel if asked.

A run directory holds

* ``config.json`` — method, resolved method options (for ``umereg`` the full
  ``RegistrationConfig``), dataset, versions; a rerun with a different method config in the
  same directory is refused (use a new ``--out`` or ``--restart``);
* ``results.jsonl`` — one record per finished pair, appended as pairs finish, so a rerun
  skips them (resume after a crash or with a larger ``--limit``);
* ``summary.json`` (see ``umereg.benchmarks.summary``), ``cre_cdf.png``,
  ``errors_scatter.png``.

A per-pair record: ``id``, ``index``, ``T_est``, ``T_gt``, ``rre_deg``, ``rte_m``, ``cre``
(unit cube), ``rmse_m`` (RMSE of the source points under T_est vs T_gt), ``time_s`` (the
method's wall time, loading excluded), ``failed`` / ``error`` (the method raised: the
estimate counts as the identity), the coarse errors and ``inlier_ratio`` when the method
reports them, ``extras`` (the method's diagnostics) and the pair's ``metadata``.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from umereg import __version__
from umereg.benchmarks.methods import Method, get_method
from umereg.benchmarks.summary import json_clean, summarize, summary_table
from umereg.datasets import KittiOdometry, PairDataset, PairList, load_3dmatch, nuscenes_layout, open_pairs
from umereg.errors import DegenerateInputError, InputError
from umereg.geometry import transform_points
from umereg.metrics import cre, registration_errors, rmse_against_truth

RESULTS_FILE = "results.jsonl"
CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"
DATASET_KINDS = ("kitti", "nuscenes", "3dmatch", "synthetic", "pairs")
INLIER_THRESHOLD = {"3dmatch": 0.1}  # metres; 0.6 m (normal-precision RTE) elsewhere


# --------------------------------------------------------------------------- datasets


def open_benchmark(
    dataset: str,
    benchmark: str,
    root: str | Path | None = None,
    poses_dir: str | Path | None = None,
    lists_dir: str | Path | None = None,
    gt: str = "list",
    only_existing: bool = False,
) -> PairList:
    """Resolve ``--dataset/--root/--benchmark`` to a ``PairList``.

    ``benchmark`` is a list file (any supported format), or a name looked up as
    ``<lists>/<name>``, ``<root>/benchmarks/<name>.jsonl`` (what ``make-benchmark``
    writes), ``<lists>/<name>_metadata.npy`` (UMERegRobust lists); for 3DMatch
    ``3DMatch`` / ``3DLoMatch`` under ``--lists`` (the gt_logs folder); for ``synthetic``
    ``kitti`` / ``rotkitti`` / ``lokitti`` / ``consecutive`` (built on first use).
    ``only_existing`` drops pairs whose scan files are missing (partial downloads).
    """
    pl = _open_benchmark(dataset, benchmark, root, poses_dir, lists_dir, gt)
    if only_existing:
        def exists(c: Any) -> bool:
            return not hasattr(c, "path") or Path(c.path).is_file()

        kept = [p for p in pl if exists(p.source) and exists(p.target)]
        pl = PairList(pl.name, kept, dict(pl.info, only_existing=True, n_listed=len(pl)))
    return pl


def _open_benchmark(
    dataset: str,
    benchmark: str,
    root: str | Path | None,
    poses_dir: str | Path | None,
    lists_dir: str | Path | None,
    gt: str,
) -> PairList:
    if dataset not in DATASET_KINDS:
        raise InputError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASET_KINDS)}")
    if dataset == "synthetic":
        from umereg.benchmarks.synthetic import open_synthetic

        return open_synthetic(benchmark, root)
    rootp = Path(root).expanduser() if root is not None else None
    if rootp is not None and not rootp.is_dir():
        raise InputError(f"--root {rootp} is not a folder")
    lists = Path(lists_dir).expanduser() if lists_dir is not None else None

    cands: list[Path] = [Path(benchmark).expanduser()]
    if lists is not None:
        cands += [lists / benchmark, lists / f"{benchmark}.jsonl", lists / f"{benchmark}.txt",
                  lists / f"{benchmark}_metadata.npy"]
    if rootp is not None:
        cands += [rootp / "benchmarks" / f"{benchmark}.jsonl", rootp / benchmark]
    path = next((c for c in cands if c.is_file()), None)

    if dataset == "3dmatch":
        if rootp is None:
            raise InputError("--dataset 3dmatch needs --root (the fragments folder)")
        if path is not None:
            return open_pairs(path, base=rootp)
        for gt_dir in [c for c in ([lists] if lists else []) + [rootp / "gt_logs", rootp] if c is not None]:
            if (gt_dir / benchmark).is_dir():
                return load_3dmatch(rootp, gt_dir, benchmark)
        raise InputError(f"3DMatch benchmark {benchmark!r} not found: pass --lists GT_LOGS_DIR (holding {benchmark}/<scene>/gt.log) or a list file")
    if dataset == "pairs":
        if path is None:
            raise InputError(f"pair list {benchmark!r} not found")
        return open_pairs(path, base=rootp)
    # kitti / nuscenes
    if rootp is None:
        raise InputError(f"--dataset {dataset} needs --root (the folder holding sequences/)")
    odo = nuscenes_layout(rootp, poses_dir) if dataset == "nuscenes" else KittiOdometry(rootp, poses_dir)
    if path is None:
        raise InputError(
            f"benchmark {benchmark!r} not found: give a list file, a name under --lists, or build one with "
            f"'umereg make-benchmark --dataset {dataset} --root {rootp}'"
        )
    return open_pairs(path, base=rootp, odometry=odo, gt=gt)


# --------------------------------------------------------------------------- one pair


def _jsonable(obj: Any) -> Any:
    return json_clean(obj)


def evaluate_pair(
    pair: Any, method: Method, options: dict[str, Any], inlier_threshold: float = 0.6
) -> dict[str, Any]:
    """Run ``method`` on one pair and score it against the pair's ground truth."""
    src, tgt = pair.load()
    T_gt = np.asarray(pair.T_target_source, dtype=np.float64)
    rec: dict[str, Any] = {"id": pair.id, "index": int(pair.metadata.get("index", 0))}
    t0 = time.perf_counter()
    extras: dict[str, Any] = {}
    try:
        T_est, extras = method(src, tgt, options)
        T_est = np.asarray(T_est, dtype=np.float64)
        if T_est.shape != (4, 4) or not np.all(np.isfinite(T_est)):
            raise ValueError(f"method returned a {T_est.shape} / non-finite transform")
        rec["failed"] = False
    except DegenerateInputError as exc:
        T_est, rec["failed"], rec["error"] = np.eye(4), True, f"{type(exc).__name__}: {exc}"
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - a method's crash on one pair is a result
        T_est, rec["failed"] = np.eye(4), True
        rec["error"] = f"{type(exc).__name__}: {exc}"
        rec["traceback"] = traceback.format_exc(limit=5)
    rec["time_s"] = time.perf_counter() - t0
    rre, rte = registration_errors(T_est, T_gt)
    rec.update(rre_deg=float(rre), rte_m=float(rte), cre=float(cre(T_est, T_gt)))
    rec["rmse_m"] = rmse_against_truth(T_est, T_gt, src)
    extras = dict(extras or {})
    Tc = extras.pop("T_coarse", None)
    if Tc is not None:
        rc, tc = registration_errors(np.asarray(Tc, dtype=np.float64), T_gt)
        rec.update(rre_coarse_deg=float(rc), rte_coarse_m=float(tc))
        rec["T_coarse"] = np.asarray(Tc, dtype=np.float64).tolist()
    corr = extras.pop("correspondences", None)
    if corr is not None:
        cs, ct = (np.asarray(c, dtype=np.float64).reshape(-1, 3) for c in corr)
        if len(cs):
            d = np.linalg.norm(transform_points(T_gt, cs) - ct, axis=1)
            rec["inlier_ratio"] = float(np.mean(d <= inlier_threshold))
            rec["n_correspondences"] = int(len(cs))
    rec["T_est"] = T_est.tolist()
    rec["T_gt"] = T_gt.tolist()
    rec["extras"] = _jsonable(extras)
    rec["metadata"] = _jsonable(pair.metadata)
    return _jsonable(rec)


def failed_record(pair: Any, message: str, inlier_threshold: float = 0.6) -> dict[str, Any]:
    """The record of a pair whose worker died on every try: the estimate counts as the identity."""
    T_gt = np.asarray(pair.T_target_source, dtype=np.float64)
    rre, rte = registration_errors(np.eye(4), T_gt)
    return _jsonable({"id": pair.id, "index": int(pair.metadata.get("index", 0)), "failed": True, "error": message,
                      "time_s": 0.0, "rre_deg": float(rre), "rte_m": float(rte), "cre": float(cre(np.eye(4), T_gt)),
                      "T_est": np.eye(4).tolist(), "T_gt": T_gt.tolist(), "extras": {},
                      "metadata": _jsonable(pair.metadata)})


class _BenchWorker:
    def __init__(self, job: "BenchJob"):
        self.job = job

    def run(self, pairs: list, shared: dict[str, Any] | None = None):
        for p in pairs:
            yield evaluate_pair(p, self.job.method, self.job.options, self.job.inlier_threshold)

    def prepare(self, cloud: Any, role: str) -> Any:  # pragma: no cover - bench tasks share no clouds
        raise NotImplementedError("benchmark workers prepare no shared clouds")


@dataclass(frozen=True)
class BenchJob:
    """A benchmark method over pairs, as a job for the batch engines (``umereg.batch.engines``)."""

    method: Method
    options: dict[str, Any]
    inlier_threshold: float
    threads: int
    cache_size: int = 0  # benchmark pairs share no prepared clouds

    def make_worker(self) -> _BenchWorker:
        return _BenchWorker(self)

    def error_row(self, pair: Any, message: str) -> dict[str, Any]:
        return failed_record(pair, message, self.inlier_threshold)

    @staticmethod
    def pair_index(pair: Any) -> int:
        return int(pair.metadata.get("index", 0))

    def fingerprint(self) -> str:
        import hashlib

        return hashlib.sha1(json.dumps([self.method.name, json_clean(self.options), self.threads], sort_keys=True,
                                       default=str).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- run files


def load_results(run_dir: str | Path) -> list[dict[str, Any]]:
    """Records of ``results.jsonl`` (a truncated last line from a crash is ignored; a pair
    recorded twice - two runs into one folder before runs locked it - counts once, first)."""
    from umereg.batch.runner import read_jsonl

    seen: set[str] = set()
    out = []
    for r in read_jsonl(Path(run_dir) / RESULTS_FILE):
        if r.get("id") not in seen:
            seen.add(r.get("id"))
            out.append(r)
    return out


LOCK_FILE = ".lock"


def _lock_run(out: Path):
    """Hold ``out/.lock`` (an advisory lock) while the returned file is open - use it as a
    context manager: a second run into the same folder at the same time would write each
    pair twice."""
    import fcntl

    fh = open(out / LOCK_FILE, "w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise InputError(f"another benchmark run is writing to {out}; wait for it or use another --out") from None
    return fh


def _identity_of(cfg: dict[str, Any]) -> dict[str, Any]:
    return {k: cfg.get(k) for k in ("method", "options", "dataset_kind", "dataset_name")}


def _default_threads() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        return os.cpu_count() or 1


def run_benchmark(
    dataset: PairDataset,
    method: str | Method,
    out_dir: str | Path,
    options: dict[str, Any] | None = None,
    *,
    limit: int | None = None,
    every: int = 1,
    workers: int = 1,
    threads: int | None = None,
    dataset_kind: str | None = None,
    info: dict[str, Any] | None = None,
    restart: bool = False,
    progress: bool = True,
    plots: bool = True,
    console: Any = None,
    engine: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Run ``method`` on every ``every``-th pair of ``dataset`` (the first ``limit`` of those).

    Returns the summary. ``every`` > 1 gives a stratified subset of a list sorted by bin.

    Finished pairs already in ``out_dir/results.jsonl`` are skipped. ``threads`` (default:
    all cores) is split over ``workers`` processes: each runs with threads // workers.
    ``engine``: ``local`` (``workers`` spawned processes; in this process for 1) or ``ray``
    (a local Ray instance, or the cluster at ``address``) - the engines of ``umereg batch``,
    one task per pair, a worker that dies replaced and its pair rerun.
    """
    m = get_method(method) if isinstance(method, str) else method
    options = dict(options or {})
    resolved = m.resolve(options)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with _lock_run(out):  # held to the end of the run, error or not
        workers = max(1, int(workers))
        threads = int(threads or _default_threads())
        per_worker = max(1, threads // workers)
        kind = dataset_kind or "pairs"
        inlier_threshold = INLIER_THRESHOLD.get(kind, 0.6)

        cfg = {
            "method": m.name,
            "options": resolved,
            "dataset_kind": kind,
            "dataset_name": getattr(dataset, "name", "?"),
            "dataset": _jsonable(dict(info or {}, **getattr(dataset, "info", {}))),
            "umereg_version": __version__,
            "inlier_threshold_m": inlier_threshold,
            "run": {"workers": workers, "threads_per_worker": per_worker, "engine": engine},
        }
        cfg_path, res_path = out / CONFIG_FILE, out / RESULTS_FILE
        if restart:
            for f in (res_path, out / SUMMARY_FILE):
                if f.exists():
                    f.unlink()
        elif cfg_path.is_file() and res_path.is_file():
            try:
                old = json.loads(cfg_path.read_text())
            except json.JSONDecodeError:
                old = {}
            if _identity_of(json_clean(old)) != _identity_of(json_clean(cfg)):
                raise InputError(
                    f"{out} holds a run with a different method, configuration or dataset; "
                    "use another --out or pass --restart to discard it"
                )
        cfg_path.write_text(json.dumps(json_clean(cfg), indent=2) + "\n")

        if int(every) < 1:
            raise InputError(f"every must be >= 1, got {every}")
        indices = list(range(0, len(dataset), int(every)))
        if limit is not None:
            indices = indices[: max(0, int(limit))]
        selected = [dataset[i] for i in indices]
        for k, p in zip(indices, selected):
            p.metadata.setdefault("index", k)
        done = {r["id"]: r for r in load_results(out)}
        todo = [p for p in selected if p.id not in done]
        run_opts = {**resolved, "n_threads": per_worker}

        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        console = console or Console(stderr=True)
        new_records: list[dict[str, Any]] = []

        def status() -> str:
            recs = [r for r in new_records if not r.get("failed")]
            ok = sum(1 for r in new_records if (r["rre_deg"] <= 1.5 and r["rte_m"] <= 0.6 and not r.get("failed")))
            return f"RR normal {100 * ok / max(1, len(new_records)):.0f}% of {len(new_records)} new ({len(new_records) - len(recs)} errors)"

        with open(res_path, "a") as fh, Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.fields[status]}"),
            console=console, disable=not progress, transient=False,
        ) as bar:
            task = bar.add_task(f"{m.name} on {cfg['dataset_name']}", total=len(todo), status=f"{len(done)} done before")

            def emit(rec: dict[str, Any]) -> None:
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                new_records.append(rec)
                bar.update(task, advance=1, status=status())

            if todo:
                from umereg.batch.engines import make_engine
                from umereg.batch.plan import Task

                job = BenchJob(m, run_opts, inlier_threshold, per_worker)
                eng = make_engine(engine, workers, address=address)
                tasks = [Task(k, [p], clouds=frozenset()) for k, p in enumerate(todo)]
                eng.run(job, tasks, emit)

        ids = [p.id for p in selected]
        by_id = {r["id"]: r for r in load_results(out)}
        records = [by_id[i] for i in ids if i in by_id]
        summary = summarize(records, kind, method=m.name, dataset=cfg["dataset_name"], dataset_kind=kind,
                            n_new=len(new_records), n_resumed=len(selected) - len(todo),
                            selection={"n_list": len(dataset), "every": int(every), "limit": limit})
        (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
        if plots and records:
            from umereg.benchmarks.plots import plot_cre_cdf, plot_error_scatter

            title = f"{m.name} on {cfg['dataset_name']}"
            plot_cre_cdf({m.name: [r.get("cre") for r in records]}, out / "cre_cdf.png", title)
            plot_error_scatter([r.get("rre_deg") for r in records], [r.get("rte_m") for r in records],
                               out / "errors_scatter.png", title)
        return summary


# --------------------------------------------------------------------------- compare


def load_run(run_dir: str | Path) -> tuple[dict[str, Any], dict[str, Any], list[dict[str, Any]]]:
    """``(config, summary, records)`` of a run directory (the summary is recomputed from the records)."""
    d = Path(run_dir)
    if not (d / RESULTS_FILE).is_file():
        raise InputError(f"{d} is not a benchmark run (no {RESULTS_FILE})")
    cfg = json.loads((d / CONFIG_FILE).read_text()) if (d / CONFIG_FILE).is_file() else {}
    saved = json.loads((d / SUMMARY_FILE).read_text()) if (d / SUMMARY_FILE).is_file() else {}
    records = sorted(load_results(d), key=lambda r: r.get("index", 0))
    sel = saved.get("selection")
    if sel:  # the summary covers the pairs of the last invocation (its --every / --limit)
        keep = range(0, int(sel["n_list"]), int(sel.get("every") or 1))
        if sel.get("limit") is not None:
            keep = keep[: int(sel["limit"])]
        wanted = set(keep)
        records = [r for r in records if r.get("index") in wanted]
    kind = cfg.get("dataset_kind")
    summary = summarize(records, kind, method=cfg.get("method"), dataset=cfg.get("dataset_name"), dataset_kind=kind)
    return cfg, summary, records


def compare_runs(
    run_dirs: Sequence[str | Path],
    out_png: str | Path | None = None,
    labels: Sequence[str] | None = None,
) -> tuple[Any, list[dict[str, Any]], Path | None]:
    """One table (a column per run) and one CRE CDF plot over several runs."""
    if not run_dirs:
        raise InputError("give at least one run directory")
    runs = [load_run(d) for d in run_dirs]
    if labels is None or len(labels) != len(runs):
        labels = []
        for d, (cfg, _, _) in zip(run_dirs, runs):
            labels.append(f"{Path(d).name}")
    summaries = [s for _, s, _ in runs]
    names = {s.get("dataset") for s in summaries}
    title = "runs on " + ", ".join(sorted(str(n) for n in names))
    table = summary_table(summaries, labels, title=title)
    png = None
    if out_png is not None:
        from umereg.benchmarks.plots import plot_cre_cdf

        png = plot_cre_cdf({lab: [r.get("cre") for r in recs] for lab, (_, _, recs) in zip(labels, runs)},
                           out_png, title)
    return table, summaries, png
