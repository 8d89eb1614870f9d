"""Compile every numba kernel of the package once, into numba's on-disk cache.

All kernels are ``@nb.njit(cache=True)``: the first process that calls one compiles it
(about 25 s for a whole registration on a 2-core machine) and writes the machine code next
to the source (``__pycache__/*.nbi, *.nbc``, or ``NUMBA_CACHE_DIR``); later processes load
it in milliseconds. :func:`warmup` runs the real code paths on small synthetic inputs so
that this compile happens at install time (``umereg warmup``, run by ``make install``)
instead of in the user's first registration:

* a simulated VLP-16 pair (the simulator's ray-casting kernels), registered with the
  ``outdoor`` preset and its default coloring (beams from the scan order, range-image SEM,
  UME descriptors, PC-FCHT selection, ICP);
* the same scans shuffled (beams by elevation clustering) with the geometric coloring;
* an unorganised cloud of sampled surfaces (no beams: the ``mls`` SEM) with the
  ``outdoor``, ``indoor`` and ``object`` presets;
* two depth fragments of a simulated room (the indoor simulator's walk planner, ray
  casting and TSDF kernels, which ``umereg make-benchmark --dataset indoor`` and indoor
  training use).

The inputs go through the public API as float64 / float32 arrays, the same types the
file readers produce, so the compiled signatures are the ones a real run asks for. A
second run finds every kernel in the cache and only re-runs the (small) registrations.

It also byte-compiles the package's own modules (``__pycache__/*.pyc``): Python writes them
on first import, except where it may not (``PYTHONDONTWRITEBYTECODE``, a read-only install),
and then every command compiled the ~60 modules a registration imports from source again,
0.1-0.4 s of each ``umereg register`` on the 2-core machine (docs/timings.md).
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

_NJIT = re.compile(r"^\s*@\s*(nb|numba)\.(njit|jit)\b", re.MULTILINE)  # a decorator line


@dataclass
class WarmupReport:
    """What :func:`warmup` did: the steps with their seconds, and the kernels."""

    steps: list[tuple[str, float]] = field(default_factory=list)
    compiled: list[str] = field(default_factory=list)  # compiled in this process (cache miss)
    loaded: list[str] = field(default_factory=list)  # loaded from the on-disk cache
    inlined: list[str] = field(default_factory=list)  # inline="always": compiled into their callers
    unreached: list[str] = field(default_factory=list)  # not called by any warm-up step
    bytecode: int = 0  # the package's modules byte-compiled now (0: all were up to date)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "steps": [{"step": s, "seconds": round(t, 3)} for s, t in self.steps],
            "compiled": self.compiled,
            "loaded": self.loaded,
            "inlined": self.inlined,
            "unreached": self.unreached,
            "bytecode": self.bytecode,
            "seconds": round(self.seconds, 3),
        }


def _pyc_current(source: Path, cached: Path) -> bool:
    """Whether ``cached`` is the ``.pyc`` Python would accept for ``source`` (the
    timestamp-based check of its 16-byte header: magic, flags, source mtime, source size)."""
    try:
        with open(cached, "rb") as f:
            head = f.read(16)
        st = source.stat()
    except OSError:
        return False
    word = lambda i: int.from_bytes(head[i : i + 4], "little")  # noqa: E731
    return (len(head) == 16 and head[:4] == importlib.util.MAGIC_NUMBER and word(4) == 0
            and word(8) == int(st.st_mtime) & 0xFFFFFFFF and word(12) == st.st_size & 0xFFFFFFFF)


def compile_bytecode() -> int:
    """Byte-compile the package's modules whose ``.pyc`` is missing or stale; how many it wrote.

    Explicit, so it works where imports do not write bytecode (``PYTHONDONTWRITEBYTECODE``).
    A folder it may not write to is skipped (0)."""
    import py_compile
    import umereg

    root = Path(umereg.__file__).parent
    written = 0
    for source in sorted(root.rglob("*.py")):
        cached = Path(importlib.util.cache_from_source(str(source)))
        try:
            if _pyc_current(source, cached):
                continue
            py_compile.compile(str(source), cfile=str(cached), doraise=True)
            written += 1
        except (OSError, py_compile.PyCompileError):
            continue  # read-only or unparsable: imports compile it as before
    return written


def kernel_modules() -> list[str]:
    """Names of the package modules whose source defines a numba kernel (a grep of the
    package's files: nothing is imported)."""
    import umereg

    root = Path(umereg.__file__).resolve().parent
    names = []
    for path in sorted(root.rglob("*.py")):
        try:
            text = path.read_text(encoding="utf-8")
        except OSError:
            continue
        if _NJIT.search(text):
            parts = path.relative_to(root.parent).with_suffix("").parts
            names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return sorted(names)


def kernels() -> dict[str, Any]:
    """``{"module.function": dispatcher}`` for every numba kernel defined in the package."""
    from numba.core.dispatcher import Dispatcher

    out = {}
    for name in kernel_modules():
        module = importlib.import_module(name)
        for attr, value in vars(module).items():
            if isinstance(value, Dispatcher) and getattr(value.py_func, "__module__", None) == name:
                out[f"{name}.{attr}"] = value
    return dict(sorted(out.items()))


# --------------------------------------------------------------------------- inputs


def _surface_cloud(rng: np.random.Generator, n: int, extent: float) -> np.ndarray:
    """(n, 3) float64 points sampled at random on a ground plane, boxes and a pole: an
    unorganised cloud with no beam structure, ``extent`` metres across."""
    h = extent / 2
    parts = [np.column_stack([rng.uniform(-h, h, (n // 2, 2)), rng.normal(0.0, extent * 1e-4, n // 2)])]
    srng = np.random.default_rng(1)  # the scene, fixed; the sampling from rng
    per_box = (n - n // 2) // 5
    for _ in range(4):
        c = srng.uniform(-0.35 * extent, 0.35 * extent, 2)
        s = srng.uniform(0.08, 0.2, 3) * extent
        u = rng.uniform(-0.5, 0.5, (per_box, 3))
        face = rng.integers(0, 5, per_box)  # 4 walls and the top
        axis = np.where(face < 2, 0, np.where(face < 4, 1, 2))
        u[np.arange(per_box), axis] = np.where(face % 2 == 0, 0.5, -0.5)
        u[face == 4, 2] = 0.5
        p = u * s
        p[:, :2] += c
        p[:, 2] += s[2] / 2
        parts.append(p)
    m = n - sum(len(p) for p in parts)
    th = rng.uniform(0, 2 * np.pi, m)
    r = 0.02 * extent
    parts.append(np.column_stack([r * np.cos(th) - 0.1 * extent, r * np.sin(th) + 0.1 * extent, rng.uniform(0, 0.3 * extent, m)]))
    return np.ascontiguousarray(np.concatenate(parts))


def _moved(points: np.ndarray, yaw_deg: float, shift: np.ndarray) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return points[:, :3] @ R.T + shift


def _rare_kernels() -> None:
    """Kernels only big inputs reach, called directly with the argument types of their
    one call site: the MLS SEM's sub-voxel map grows (``_regrow_sub``) only past about
    2**20 points."""
    from umereg.sem import surface

    tab = np.full((64, 6), -1, np.int64)
    surface._regrow_sub(tab, tab.copy(), 63)


# --------------------------------------------------------------------------- warm-up


def _fresh_index(dispatcher: Any) -> bool:
    """Whether numba's on-disk cache holds code for ``dispatcher`` compiled from its
    current source (numba drops an index whose source file changed since)."""
    cache = getattr(dispatcher, "_cache", None)
    cache_file = getattr(cache, "_cache_file", None)
    if cache_file is None:  # cache=False, or a numba without this internal
        return False
    try:
        return bool(cache_file._load_index())
    except Exception:
        return False


def _state_path(all_kernels: dict[str, Any]) -> Path | None:
    """Where the record of the last complete warm-up lives: beside the cache of the first
    kernel (a folder numba has checked it can write)."""
    import numba

    for disp in all_kernels.values():
        path = getattr(getattr(disp, "_cache", None), "_cache_path", None)
        if path:
            return Path(path) / f"umereg-warmup-numba{numba.__version__}.json"
    return None


def _read_state(path: Path | None) -> dict[str, Any] | None:
    if path is None:
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _up_to_date(all_kernels: dict[str, Any], state: dict[str, Any] | None, full: bool) -> bool:
    """True when a complete warm-up ran before with the same kernels and every kernel it
    cached is still fresh on disk (no source file changed since)."""
    if not state or (full and not state.get("full")):
        return False
    if sorted(state.get("kernels", [])) != sorted(all_kernels):
        return False
    cached = state.get("cached", [])
    return bool(cached) and all(name in all_kernels and _fresh_index(all_kernels[name]) for name in cached)


def warmup(*, log: Callable[[str], None] | None = print, full: bool = True, force: bool = False) -> WarmupReport:
    """Run every kernel once so that numba compiles it into the on-disk cache.

    ``log`` receives one line per step (None: silent). ``full=False`` skips the
    shuffled-scan and indoor / object steps (their kernels compile on first use then).
    Idempotent: when a previous warm-up cached every kernel and no kernel source changed
    since, it returns at once (``force=True`` runs the steps anyway). Returns a
    :class:`WarmupReport`.
    """
    say = log or (lambda _msg: None)
    report = WarmupReport()
    t_start = time.perf_counter()
    report.bytecode = compile_bytecode()
    if report.bytecode:
        say(f"umereg warmup: byte-compiled {report.bytecode} modules of the package")
    all_kernels = kernels()
    state_path = _state_path(all_kernels)

    if not force and _up_to_date(all_kernels, _read_state(state_path), full):
        state = _read_state(state_path) or {}
        report.loaded = list(state.get("cached", []))
        report.unreached = list(state.get("unreached", []))
        report.inlined = [q for q, d in all_kernels.items() if d.targetoptions.get("inline") == "always"
                          and q not in report.loaded]
        report.seconds = time.perf_counter() - t_start
        say(f"umereg warmup: all {len(report.loaded)} cached kernels are up to date "
            f"(cache beside {state_path.parent}); nothing to do (--force reruns)")
        say(f"done in {report.seconds:.1f} s")
        return report

    import umereg
    from umereg.sim import simulate_pair

    def step(name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "no weights for this preset: geometric coloring"
            out = fn()
        dt = time.perf_counter() - t0
        report.steps.append((name, dt))
        say(f"  {name}: {dt:.1f} s")
        return out

    # small inputs: the kernels' argument types depend neither on sizes nor on thread counts;
    # one thread, because torch's scatter ops crawl with 2 OpenMP threads on a loaded machine
    small = {"n_keypoints": 1500, "matching.n_hypotheses": 300, "selection.n_points": 3000, "n_threads": 1}
    geometric = {"coloring.kind": "geometric"}

    say("umereg warmup: compiling the numba kernels into the on-disk cache")
    src, tgt, _ = step("simulate a VLP-16 pair (world, ray casting)",
                       lambda: simulate_pair(world_seed=0, sensor="vlp16", distance_m=5))
    step("register it, outdoor preset, default coloring (scan-order beams, range-image SEM)",
         lambda: umereg.register(src, tgt, preset="outdoor", **small))
    rng = np.random.default_rng(0)
    if full:
        step("register it shuffled, geometric coloring (elevation beams)",
             lambda: umereg.register(src[rng.permutation(len(src))], tgt[rng.permutation(len(tgt))],
                                     preset="outdoor", **geometric, **small))
    presets = (("outdoor", 40.0), ("indoor", 40.0 / 12), ("object", 0.4)) if full else (("outdoor", 40.0),)
    for name, extent in presets:
        a = _surface_cloud(rng, 20_000, extent)
        b = _moved(_surface_cloud(rng, 20_000, extent), 30.0, np.array([0.05, -0.03, 0.0]) * extent)
        step(f"register an unorganised cloud, {name} preset, geometric coloring (mls SEM)",
             lambda a=a, b=b, name=name: umereg.register(a, b, preset=name, **geometric, **small))
    if full:
        from umereg.sim import indoor

        def room_pair():
            sf = indoor.make_scene_fragments(0, 2, frames_per_fragment=3, min_views=1)
            return indoor.fragment_pairs(sf, min_overlap=0.0)

        step("simulate two depth fragments (room, hand-held walk, ray casting, TSDF fusion, overlap)", room_pair)
        try:
            step("kernels only big inputs reach (MLS map growth)", _rare_kernels)
        except Exception as exc:  # a renamed / re-typed internal: it compiles on first use instead
            say(f"  kernels only big inputs reach: skipped ({type(exc).__name__}: {exc})")

    for qual, disp in all_kernels.items():
        if sum(getattr(disp, "_cache_misses", {}).values()):
            report.compiled.append(qual)
        elif sum(getattr(disp, "_cache_hits", {}).values()) or _fresh_index(disp):  # callees load with their callers
            report.loaded.append(qual)
        elif disp.targetoptions.get("inline") == "always":
            report.inlined.append(qual)
        else:
            report.unreached.append(qual)
    report.seconds = time.perf_counter() - t_start
    say(f"{len(all_kernels)} kernels: {len(report.compiled)} compiled now, {len(report.loaded)} already in the cache, "
        f"{len(report.inlined)} inlined into their callers"
        + (f"; not reached: {', '.join(report.unreached)}" if report.unreached else ""))
    cached = sorted(q for q in report.compiled + report.loaded if _fresh_index(all_kernels[q]))
    if state_path is not None and cached:
        state = {"full": full, "kernels": sorted(all_kernels), "cached": cached, "unreached": report.unreached}
        try:
            state_path.parent.mkdir(parents=True, exist_ok=True)
            state_path.write_text(json.dumps(state, indent=1))
        except OSError:
            pass  # no record: the next warm-up just runs again
    say(f"done in {report.seconds:.1f} s")
    return report
