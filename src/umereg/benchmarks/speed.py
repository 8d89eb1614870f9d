"""Speed benchmark of peers: several registration methods on the same pairs, in one run.

Every method runs in its own child process (``python -m umereg.benchmarks.speed child``),
one after the other, so that its peak RSS is its own and no method inherits another's
thread pools, JIT caches or allocator. Each child gets the same inputs (the scans read
from disk, not preprocessed), the same thread budget (``OMP/MKL/OPENBLAS/NUMBA_NUM_THREADS``,
the method's ``n_threads`` and, with ``pin``, a CPU affinity of that many cores, which also
bounds TBB pools) and runs

* one warm-up registration of the first pair (lazy imports, numba JIT, model loading:
  reported as ``warmup_wall_s``, excluded from the figures),
* then ``runs`` registrations of every pair, each timed with ``time.perf_counter`` (wall)
  and ``time.process_time`` (CPU seconds of all the process's threads).

Per method the report holds the median and p90 of the wall and CPU seconds over all
(pair, run) registrations, the registration recall at normal precision (RRE <= 1.5 deg,
RTE <= 0.6 m, ``umereg.metrics``), the median per-stage wall / CPU seconds when the
method reports them (``extras["timings"]`` and ``extras["cpu_times"]`` or, for umereg,
``extras["info"]["cpu_times"]``), the RSS after loading the inputs and the peak RSS
(``VmHWM``), plus the load average before and after. ``pause_pids`` are sent SIGSTOP for
the whole measurement and SIGCONT afterwards, always (``finally``; SIGTERM and SIGHUP are
turned into KeyboardInterrupt meanwhile so they reach it too).

Entry points: :func:`run_speed_benchmark` and ``umereg bench-speed``.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from umereg.errors import InputError

DEFAULT_METHODS = ("umereg", "kiss-matcher", "fpfh-ransac")
DEFAULT_PAIRS = (("00", "000005", "000000"), ("00", "000015", "000000"))
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")
JSON_FILE = "speed.json"
MD_FILE = "speed.md"


# --------------------------------------------------------------------------- pairs


def default_kitti_root() -> Path:
    """``$UMEREG_SHARED_DATA/kitti``, else ``../shared/data/kitti`` beside the checkout."""
    env = os.environ.get("UMEREG_SHARED_DATA")
    if env:
        return Path(env) / "kitti"
    here = Path(__file__).resolve()
    for base in (Path.cwd(), *here.parents):
        cand = base.parent / "shared" / "data" / "kitti"
        if cand.is_dir():
            return cand
    return Path.cwd().parent / "shared" / "data" / "kitti"


def _frame(f: Any) -> str:
    s = str(f).strip()
    return f"{int(s):06d}" if s.isdigit() else s


def kitti_pairs(
    root: str | Path | None = None,
    pairs: Sequence[tuple[str, Any, Any]] | None = DEFAULT_PAIRS,
    all_pairs: bool = False,
) -> list[dict[str, Any]]:
    """Pairs of ``root/pairs.txt`` (``umereg.datasets.kitti.read_pairs_table``) as dicts
    ``id, seq, src, tgt, source, target (paths), T_target_source (4x4 list)``.

    ``pairs`` selects ``(seq, source frame, target frame)`` rows (frames as ints or
    ``NNNNNN``); ``all_pairs`` takes every row of the table.
    """
    from umereg.datasets.kitti import read_pairs_table

    root = Path(root) if root is not None else default_kitti_root()
    table = read_pairs_table(root / "pairs.txt")
    index = {(str(seq), _frame(s), _frame(t)): T for seq, s, t, T in table}
    if all_pairs:
        keys = [(str(seq), _frame(s), _frame(t)) for seq, s, t, _ in table]
    else:
        keys = []
        for seq, s, t in pairs or ():
            key = (str(seq), _frame(s), _frame(t))
            if key not in index:
                raise InputError(f"pair {key[1]} -> {key[2]} of sequence {key[0]} is not in {root / 'pairs.txt'}")
            keys.append(key)
    if not keys:
        raise InputError("no pairs selected")
    out = []
    for seq, s, t in keys:
        paths = [root / "sequences" / seq / "velodyne" / f"{f}.bin" for f in (s, t)]
        for p in paths:
            if not p.is_file():
                raise InputError(f"scan {p} does not exist")
        out.append({"id": f"{seq}:{s}->{t}", "seq": seq, "src": s, "tgt": t, "source": str(paths[0]),
                    "target": str(paths[1]), "T_target_source": np.asarray(index[(seq, s, t)]).tolist()})
    return out


# --------------------------------------------------------------------------- methods


def method_specs(
    methods: Sequence[str] = DEFAULT_METHODS,
    preset: str = "outdoor",
    coloring: str | None = None,
    sets: dict[str, dict[str, Any]] | None = None,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """``[{label, method, options}]`` with each method's options resolved (bad options fail here,
    before any child starts). ``sets`` maps a method name to its overrides."""
    from umereg.benchmarks.methods import get_method

    sets = dict(sets or {})
    unknown = [k for k in sets if k not in methods]
    if unknown:
        raise InputError(f"--set for method(s) {unknown} that are not benchmarked ({', '.join(methods)})")
    specs, seen = [], set()
    for name in methods:
        if name in seen:
            raise InputError(f"method {name!r} given twice")
        seen.add(name)
        m = get_method(name)
        opts: dict[str, Any] = {"preset": preset, "overrides": dict(sets.get(name) or {}), "seed": seed}
        if name == "umereg" and coloring:
            opts["coloring"] = coloring
        specs.append({"label": name, "method": name, "options": m.resolve(opts)})
    return specs


def parse_method_sets(items: Sequence[str] | None) -> dict[str, dict[str, Any]]:
    """``["umereg:n_keypoints=5000", "kiss-matcher:voxel=0.5"]`` -> ``{method: {key: value}}``
    (values parsed as JSON when they parse)."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        head, sep, value = item.partition("=")
        meth, colon, key = head.partition(":")
        if not sep or not colon or not meth.strip() or not key.strip():
            raise InputError(f"--set expects METHOD:KEY=VALUE, got {item!r}")
        try:
            val: Any = json.loads(value)
        except json.JSONDecodeError:
            val = value
        out.setdefault(meth.strip(), {})[key.strip()] = val
    return out


# --------------------------------------------------------------------------- pausing


def _proc_stat(pid: int) -> tuple[str, int] | None:
    """(state, ppid) of a process from /proc, None when it does not exist."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    rest = raw[raw.rfind(")") + 2:].split()
    return rest[0], int(rest[1])


def _ancestors() -> set[int]:
    out, pid = set(), os.getpid()
    while pid > 1 and pid not in out:
        out.add(pid)
        st = _proc_stat(pid)
        if st is None:
            break
        pid = st[1]
    out.add(1)
    return out


def _descendants(pids: Sequence[int]) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            st = _proc_stat(int(d.name))
            if st is not None:
                children.setdefault(st[1], []).append(int(d.name))
    out, todo = [], list(pids)
    while todo:
        p = todo.pop()
        for c in children.get(p, []):
            if c not in out and c not in pids:
                out.append(c)
                todo.append(c)
    return out


def parse_pids(value: str | Sequence[int] | None) -> list[int]:
    if value is None or value == "":
        return []
    items = value.split(",") if isinstance(value, str) else list(value)
    pids = []
    for v in items:
        s = str(v).strip()
        if not s:
            continue
        if not s.isdigit():
            raise InputError(f"--pause-pids expects comma-separated process ids, got {s!r}")
        pids.append(int(s))
    return pids


@contextlib.contextmanager
def paused(pids: Sequence[int], tree: bool = False, log: Any = None) -> Iterator[list[int]]:
    """SIGSTOP ``pids`` (and, with ``tree``, their descendants) for the block; SIGCONT them after,
    always. Refuses this process, its ancestors and pid 1; skips processes already stopped
    (they are not ours to resume). Yields the pids actually stopped."""
    log = log or (lambda msg: print(msg, file=sys.stderr))
    pids = [int(p) for p in pids]
    forbidden = _ancestors()
    for p in pids:
        if p in forbidden:
            raise InputError(f"refusing to pause pid {p}: it is this process, one of its ancestors or init")
        if _proc_stat(p) is None:
            raise InputError(f"no process with pid {p}")
    targets = list(pids) + (_descendants(pids) if tree else [])
    targets = [p for p in targets if p not in forbidden]
    stopped: list[int] = []
    old = {}

    def _interrupt(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt(f"signal {signum}")

    if targets:
        for sig in (signal.SIGTERM, signal.SIGHUP):
            try:
                old[sig] = signal.signal(sig, _interrupt)
            except (ValueError, OSError):  # not the main thread
                pass
    try:
        for p in targets:
            st = _proc_stat(p)
            if st is None:
                continue
            if st[0] in ("T", "t"):
                log(f"pid {p} is already stopped: left as it is")
                continue
            try:
                os.kill(p, signal.SIGSTOP)
            except ProcessLookupError:
                continue
            except PermissionError:
                raise InputError(f"not allowed to stop pid {p}") from None
            stopped.append(p)
        if stopped:
            log(f"paused (SIGSTOP) pids {', '.join(map(str, stopped))}")
        yield stopped
    finally:
        prev_int = None
        with contextlib.suppress(ValueError, OSError):
            prev_int = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not skip SIGCONT
        try:
            for p in stopped:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p, signal.SIGCONT)
            if stopped:
                log(f"resumed (SIGCONT) pids {', '.join(map(str, stopped))}")
        finally:
            if prev_int is not None:
                signal.signal(signal.SIGINT, prev_int)
            for sig, h in old.items():
                signal.signal(sig, h)


# --------------------------------------------------------------------------- child


def _status_kib(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return None


def _mib(kib: float | None) -> float | None:
    return None if kib is None else round(kib / 1024.0, 1)


def _stage_cpu(extras: dict[str, Any]) -> dict[str, float]:
    c = extras.get("cpu_times")
    if c is None:
        c = (extras.get("info") or {}).get("cpu_times")
    return {k: float(v) for k, v in (c or {}).items()}


def _child(job_path: str, out_path: str) -> int:
    """Run one method over the job's pairs; write the measurements to ``out_path``."""
    import resource
    import warnings

    job = json.loads(Path(job_path).read_text())
    threads = int(job["threads"])
    if job.get("cpus"):
        with contextlib.suppress(AttributeError, OSError):
            os.sched_setaffinity(0, set(job["cpus"]))
    out: dict[str, Any] = {"label": job["label"], "method": job["method"], "pid": os.getpid()}

    def write() -> None:
        Path(out_path).write_text(json.dumps(out))

    try:
        from umereg.benchmarks.methods import get_method
        from umereg.benchmarks.summary import json_clean
        from umereg.io import read_points
        from umereg.metrics import NORMAL_PRECISION, registration_errors

        m = get_method(job["method"])
        opts = {**job["options"], "n_threads": threads}
        t0 = time.perf_counter()
        clouds = [(read_points(p["source"]), read_points(p["target"])) for p in job["pairs"]]
        out["io_s"] = time.perf_counter() - t0
        out["n_points"] = [[int(len(s)), int(len(t))] for s, t in clouds]
        out["rss_loaded_mib"] = _mib(_status_kib("VmRSS"))
        max_rre, max_rte = NORMAL_PRECISION
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for w in range(int(job.get("warmup", 1))):
                t0 = time.perf_counter()
                m(clouds[0][0], clouds[0][1], opts)  # an InputError here (missing package) ends the child
                out.setdefault("warmup_walls_s", []).append(time.perf_counter() - t0)
                out.setdefault("warmup_wall_s", out["warmup_walls_s"][0])  # the first call: imports, JIT, model
            if "torch" in sys.modules:
                out["torch_threads"] = int(sys.modules["torch"].get_num_threads())
            runs = []
            for k, pair in enumerate(job["pairs"]):
                src, tgt = clouds[k]
                T_gt = np.asarray(pair["T_target_source"], dtype=np.float64)
                for r in range(int(job["runs"])):
                    rec: dict[str, Any] = {"pair": pair["id"], "run": r}
                    t0, c0 = time.perf_counter(), time.process_time()
                    try:
                        T, extras = m(src, tgt, opts)
                        rec["failed"] = False
                    except InputError:
                        raise
                    except Exception as exc:  # noqa: BLE001 - a method's crash on a pair is a result
                        T, extras = np.eye(4), {}
                        rec["failed"], rec["error"] = True, f"{type(exc).__name__}: {exc}"
                    rec["wall_s"] = time.perf_counter() - t0
                    rec["cpu_s"] = time.process_time() - c0
                    rre, rte = registration_errors(np.asarray(T, dtype=np.float64), T_gt)
                    rec.update(rre_deg=float(rre), rte_m=float(rte),
                               ok=bool(rre <= max_rre and rte <= max_rte and not rec["failed"]))
                    Tc = (extras or {}).get("T_coarse")
                    if Tc is not None:
                        rc, tc = registration_errors(np.asarray(Tc, dtype=np.float64), T_gt)
                        rec.update(rre_coarse_deg=float(rc), rte_coarse_m=float(tc))
                    rec["stages_wall"] = {k2: float(v) for k2, v in ((extras or {}).get("timings") or {}).items()}
                    rec["stages_cpu"] = _stage_cpu(extras or {})
                    for key in ("confidence", "valid", "fitness"):
                        if key in (extras or {}):
                            rec[key] = extras[key]
                    runs.append(json_clean(rec))
            out["runs"] = runs
    except InputError as exc:
        out["error"] = str(exc)
    except Exception as exc:  # noqa: BLE001
        out["error"] = f"{type(exc).__name__}: {exc}"
    ru = resource.getrusage(resource.RUSAGE_SELF)
    out["peak_rss_mib"] = _mib(_status_kib("VmHWM")) or round(ru.ru_maxrss / 1024.0, 1)
    out["ru_maxrss_mib"] = round(ru.ru_maxrss / 1024.0, 1)
    out["process_cpu_s"] = ru.ru_utime + ru.ru_stime
    with contextlib.suppress(OSError):
        out["affinity"] = sorted(os.sched_getaffinity(0))
    write()
    return 0


# --------------------------------------------------------------------------- parent


def _loadavg() -> list[float] | None:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return None


def _pct(values: Sequence[float], q: float) -> float | None:
    v = [float(x) for x in values if x is not None and np.isfinite(x)]
    return float(np.percentile(v, q)) if v else None


def summarize_runs(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Median / p90 wall and CPU seconds, RR normal, per-pair and per-stage medians of a method's runs."""
    walls = [r["wall_s"] for r in runs]
    cpus = [r["cpu_s"] for r in runs]
    s: dict[str, Any] = {
        "n_runs": len(runs),
        "n_failed": int(sum(1 for r in runs if r.get("failed"))),
        "median_wall_s": _pct(walls, 50),
        "p90_wall_s": _pct(walls, 90),
        "median_cpu_s": _pct(cpus, 50),
        "p90_cpu_s": _pct(cpus, 90),
        "rr_normal": float(np.mean([bool(r.get("ok")) for r in runs])) if runs else None,
    }
    if s["median_wall_s"]:
        s["cpu_per_wall"] = s["median_cpu_s"] / s["median_wall_s"]
    per_pair: dict[str, Any] = {}
    for pid in dict.fromkeys(r["pair"] for r in runs):
        rr = [r for r in runs if r["pair"] == pid]
        per_pair[pid] = {
            "median_wall_s": _pct([r["wall_s"] for r in rr], 50),
            "median_cpu_s": _pct([r["cpu_s"] for r in rr], 50),
            "rr_normal": float(np.mean([bool(r.get("ok")) for r in rr])),
            "rre_deg": _pct([r["rre_deg"] for r in rr], 50),
            "rte_m": _pct([r["rte_m"] for r in rr], 50),
        }
        if any("rre_coarse_deg" in r for r in rr):
            per_pair[pid]["rre_coarse_deg"] = _pct([r.get("rre_coarse_deg", np.nan) for r in rr], 50)
            per_pair[pid]["rte_coarse_m"] = _pct([r.get("rte_coarse_m", np.nan) for r in rr], 50)
    s["per_pair"] = per_pair
    stages: dict[str, Any] = {}
    names = list(dict.fromkeys(k for r in runs for k in list(r.get("stages_wall", {})) + list(r.get("stages_cpu", {}))))
    for name in names:
        stages[name] = {
            "median_wall_s": _pct([r.get("stages_wall", {}).get(name, np.nan) for r in runs], 50),
            "median_cpu_s": _pct([r.get("stages_cpu", {}).get(name, np.nan) for r in runs], 50),
        }
    s["stages"] = stages
    return s


def _versions() -> dict[str, str | None]:
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {}
    for dist in ("umereg", "numpy", "torch", "small_gicp", "kiss-matcher", "open3d-cpu", "open3d"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = None
    return out


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _child_env(threads: int, omp_wait_policy: str | None = None) -> dict[str, str]:
    """The environment variables set for every method's process (the rest is inherited)."""
    env = {k: str(threads) for k in THREAD_ENV}
    env["NUMBA_NUM_THREADS"] = str(max(1, min(threads, os.cpu_count() or threads)))
    if omp_wait_policy:
        policy = str(omp_wait_policy).upper()
        if policy not in ("PASSIVE", "ACTIVE"):
            raise InputError(f"omp_wait_policy must be passive or active, got {omp_wait_policy!r}")
        env["OMP_WAIT_POLICY"] = policy
    return env


def _run_child(spec: dict[str, Any], job: dict[str, Any], child_env: dict[str, str], timeout: float | None) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="umereg-speed-") as tmp:
        jp, op = Path(tmp) / "job.json", Path(tmp) / "out.json"
        jp.write_text(json.dumps(job))
        env = {**os.environ, **child_env}
        env.setdefault("PYTHONWARNINGS", "ignore")
        cmd = [sys.executable, "-m", "umereg.benchmarks.speed", "child", str(jp), str(op)]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            output, _ = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            output, _ = proc.communicate()
            return {"label": spec["label"], "method": spec["method"],
                    "error": f"timed out after {timeout:.0f} s", "child_output": (output or "")[-2000:]}
        except BaseException:  # Ctrl-C: do not leave the child running
            proc.kill()
            proc.wait()
            raise
        elapsed = time.perf_counter() - t0
        if proc.returncode != 0 or not op.is_file():
            return {"label": spec["label"], "method": spec["method"],
                    "error": f"child exited with code {proc.returncode}", "child_output": (output or "")[-2000:]}
        res = json.loads(op.read_text())
        res["child_wall_s"] = elapsed
        if res.get("error") and output:
            res["child_output"] = output[-2000:]
        return res


def run_speed_benchmark(
    pairs: Sequence[dict[str, Any]],
    specs: Sequence[dict[str, Any]],
    out_dir: str | Path | None = None,
    *,
    threads: int = 2,
    runs: int = 3,
    warmup: int = 1,
    pin: bool = True,
    pause_pids: Sequence[int] = (),
    pause_tree: bool = False,
    timeout: float | None = None,
    omp_wait_policy: str | None = None,
    log: Any = None,
) -> dict[str, Any]:
    """Run every method spec over ``pairs`` (see :func:`kitti_pairs`, :func:`method_specs`) in one
    child process each; returns the report and, with ``out_dir``, writes ``speed.json`` and ``speed.md``.

    ``omp_wait_policy`` ("passive" / "active") sets ``OMP_WAIT_POLICY`` for every method: on a
    loaded machine OpenMP's default spin-wait at barriers burns CPU while the other threads
    are descheduled (measured here: umereg's learned coloring 4.1 -> 0.5 CPU-s with passive);
    None inherits the caller's environment."""
    log = log or (lambda msg: print(msg, file=sys.stderr))
    threads, runs = int(threads), int(runs)
    if threads < 1:
        raise InputError(f"threads must be >= 1, got {threads}")
    if runs < 1:
        raise InputError(f"runs must be >= 1, got {runs}")
    if not pairs:
        raise InputError("no pairs")
    if not specs:
        raise InputError("no methods")
    try:
        avail = sorted(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        avail = list(range(os.cpu_count() or 1))
    child_env = _child_env(threads, omp_wait_policy)
    inherited = {k: os.environ[k] for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME") if k in os.environ}
    cpus = None
    if pin:
        if threads > len(avail):
            log(f"warning: {threads} threads asked, {len(avail)} cores available: threads share cores")
            cpus = avail
        else:
            cpus = avail[:threads]
    report: dict[str, Any] = {
        "pairs": [{k: p[k] for k in ("id", "seq", "src", "tgt", "source", "target")} for p in pairs],
        "threads": threads, "runs": runs, "warmup": int(warmup), "cpus": cpus,
        "env": {**inherited, **child_env},
        "host": {"n_cpus": os.cpu_count(), "affinity": avail, "cpu_model": _cpu_model(),
                 "python": platform.python_version(), "platform": platform.platform()},
        "versions": _versions(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "loadavg_start": _loadavg(), "methods": {},
    }
    with paused(pause_pids, tree=pause_tree, log=log) as stopped:
        report["paused_pids"] = stopped
        report["loadavg_after_pause"] = _loadavg()
        for spec in specs:
            job = {"label": spec["label"], "method": spec["method"], "options": spec["options"], "pairs": list(pairs),
                   "threads": threads, "runs": runs, "warmup": int(warmup), "cpus": cpus}
            la0 = _loadavg()
            log(f"{spec['label']}: {len(pairs)} pair(s) x {runs} run(s) + {int(warmup)} warm-up, {threads} thread(s)")
            res = _run_child(spec, job, child_env, timeout)
            res["options"] = spec["options"]
            res["loadavg_before"], res["loadavg_after"] = la0, _loadavg()
            if res.get("error"):
                log(f"{spec['label']}: error: {res['error']}")
            else:
                res["summary"] = summarize_runs(res.get("runs", []))
                sm = res["summary"]
                log(f"{spec['label']}: median {sm['median_wall_s']:.2f} s wall, {sm['median_cpu_s']:.2f} s CPU, "
                    f"RR {100 * sm['rr_normal']:.0f} %, peak RSS {res.get('peak_rss_mib')} MiB")
            report["methods"][spec["label"]] = res
    report["loadavg_end"] = _loadavg()
    report["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        from umereg.benchmarks.summary import json_clean

        (out / JSON_FILE).write_text(json.dumps(json_clean(report), indent=2) + "\n")
        (out / MD_FILE).write_text(markdown_report(report))
    return report


# --------------------------------------------------------------------------- report


def _f(x: Any, nd: int = 2) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def markdown_report(report: dict[str, Any]) -> str:
    """Markdown tables of a report: one row per method, then the per-stage medians."""
    la = lambda v: "?" if not v else " / ".join(f"{x:.2f}" for x in v)  # noqa: E731
    pairs = ", ".join(p["id"] for p in report["pairs"])
    lines = [
        f"Pairs: {pairs}; {report['runs']} run(s) per pair after {report['warmup']} warm-up; "
        f"{report['threads']} thread(s){' pinned to CPUs ' + ','.join(map(str, report['cpus'])) if report.get('cpus') else ''}; "
        f"{report['host'].get('n_cpus')} cores ({report['host'].get('cpu_model') or '?'}); "
        f"OMP_WAIT_POLICY {report.get('env', {}).get('OMP_WAIT_POLICY', 'unset (spin, then sleep)')}.",
        f"Load average (1/5/15 min): {la(report.get('loadavg_start'))} at start, "
        f"{la(report.get('loadavg_after_pause'))} after pausing {report.get('paused_pids') or 'nothing'}, "
        f"{la(report.get('loadavg_end'))} at end. Started {report.get('started')}.",
        "",
        "| method | runs | median wall (s) | p90 wall (s) | median CPU (s) | p90 CPU (s) | CPU / wall | RR normal | "
        "warm-up wall (s) | RSS loaded (MiB) | peak RSS (MiB) | load avg before → after |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, res in report["methods"].items():
        if res.get("error"):
            lines.append(f"| {label} | error: {res['error']} | | | | | | | | | | |")
            continue
        s = res["summary"]
        lines.append(
            f"| {label} | {s['n_runs']} | {_f(s['median_wall_s'])} | {_f(s['p90_wall_s'])} | {_f(s['median_cpu_s'])} | "
            f"{_f(s['p90_cpu_s'])} | {_f(s.get('cpu_per_wall'))} | {100 * s['rr_normal']:.0f} % "
            f"({sum(1 for r in res['runs'] if r.get('ok'))}/{s['n_runs']}) | {_f(res.get('warmup_wall_s'))} | "
            f"{_f(res.get('rss_loaded_mib'), 0)} | {_f(res.get('peak_rss_mib'), 0)} | "
            f"{_f((res.get('loadavg_before') or [None])[0])} → {_f((res.get('loadavg_after') or [None])[0])} |"
        )
    lines += ["", "| method | pair | median wall (s) | median CPU (s) | RRE (°) | RTE (m) | RRE / RTE before refinement |",
              "|---|---|---|---|---|---|---|"]
    for label, res in report["methods"].items():
        for pid, pp in (res.get("summary") or {}).get("per_pair", {}).items():
            coarse = (f"{_f(pp.get('rre_coarse_deg'))} / {_f(pp.get('rte_coarse_m'), 3)}"
                      if "rre_coarse_deg" in pp else "–")
            lines.append(f"| {label} | {pid} | {_f(pp['median_wall_s'])} | {_f(pp['median_cpu_s'])} | "
                         f"{_f(pp['rre_deg'], 3)} | {_f(pp['rte_m'], 3)} | {coarse} |")
    lines += ["", "| method | stage | median wall (s) | median CPU (s) |", "|---|---|---|---|"]
    for label, res in report["methods"].items():
        for name, st in (res.get("summary") or {}).get("stages", {}).items():
            lines.append(f"| {label} | {name} | {_f(st['median_wall_s'], 3)} | {_f(st['median_cpu_s'], 3)} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "child":
        sys.exit(_child(sys.argv[2], sys.argv[3]))
    print("usage: python -m umereg.benchmarks.speed child JOB.json OUT.json (run by umereg bench-speed)", file=sys.stderr)
    sys.exit(2)
