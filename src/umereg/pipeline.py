"""The registration pipeline: composes the stages, data flowing one way.

    SEM -> coloring -> keypoints -> UME descriptors -> d_pF matching -> RTUME
        -> PC-FCHT selection -> free-space verification (unsure pairs) -> ICP refinement

The stages up to the descriptors (and the ICP index) depend on one cloud only: the
``Registrar`` runs them once per cloud (``prepare``) and keeps them in a
``PreparedCloud``; a pair then costs matching, estimation, selection and refinement.
Every random draw comes from a generator seeded by ``(config.seed, stage)``, so a cloud's
preparation does not depend on which pair it is in, and a pair's result does not depend
on whether its clouds were prepared beforehand.

A pair runs in one to three passes (``keypoints.first_pass``): few keypoints and hypotheses
first, all of them only when the first pass's best hypotheses disagree, and more hypotheses
over those keypoints when the second pass's disagree too. When the first pass was unsure
and the clouds are sensor-frame scans (``config.sensor_frame``), ``umereg.verification``
re-checks the answer against the best hypotheses of every pass (cheap wide ICP, free-space
test, exact score) and may replace it; with ``verification.without_sensors`` (the indoor
preset's fused fragments) the same runs without the free-space test, each candidate's
score weighed by ``umereg.interior`` (points put inside the other cloud but on nothing). The result's
``p_correct`` / ``verdict`` come from ``umereg.trust`` on the signals of the chosen answer.

Precision: each cloud is equalised in its own frame (float64), then centred on the mean
of its SEM points; every later stage works in those local frames, and the final transform
is composed back, T_target_source = T(c_t) T_local T(-c_s). Coordinates 10^6 m from the
origin (UTM) therefore lose no precision; the SEM's voxel grid is anchored at the input's
origin, though, so an offset that is not a multiple of rho changes which voxels it keeps
(results then agree to ICP precision, ~1e-4 rad / 2 mm, not bit for bit).

Nothing here reads ground truth or semantic labels.
"""

from __future__ import annotations

import copy
import sys
import threading
import time
import warnings
from contextlib import contextmanager
from typing import Any

import numba
import numpy as np

from umereg.sem import equalize
from umereg.coloring.base import Coloring
from umereg.coloring.factory import make_coloring
from umereg.coloring.geometric import GeometricColoring
from umereg.config import RegistrationConfig
from umereg.errors import DegenerateInputError, InputError
from umereg.estimation import rtume
from umereg.geometry import make_T, translation_T
from umereg.inputs import as_points
from umereg.matching import draw_matches, search_matches
from umereg.refinement import IcpCloud, alignment_stats, prepare_icp, refine_prepared
from umereg.result import RegistrationResult
from umereg.trust import assess
from umereg.selection import (
    FeatureCorrelationScorer,
    SelectionSource,
    SelectionTarget,
    agreement,
    prepare_selection_source,
    prepare_selection_target,
    select,
)
from umereg.ume.descriptors import local_ume
from umereg.ume.distance import grassmann_bases, projection_vectors
from umereg.verification import verify


def _loaded_torch():
    """torch if something in this process imported it, else None: the pipeline itself never
    imports torch (the network runs on numba; torch comes in only with a torch-engine
    coloring or the bf16 matching of large descriptor sets, which then set its threads)."""
    return sys.modules.get("torch")


@contextmanager
def _threads(n: int):
    """Run numba (and torch, if loaded) with ``n`` threads (0 = leave as is)."""
    if n <= 0:
        yield
        return
    torch = _loaded_torch()
    old_nb = numba.get_num_threads()
    old_torch = torch.get_num_threads() if torch is not None else None
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    if torch is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(old_nb)
        if torch is not None and old_torch is not None:
            torch.set_num_threads(old_torch)


@contextmanager
def _torch_threads(n: int):
    """Run torch (if loaded) with ``n`` threads inside (0 = leave as is)."""
    torch = _loaded_torch()
    if n <= 0 or torch is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class _Timer:
    """Wall-clock seconds per stage, and CPU seconds (all threads) for load-independent comparisons."""

    def __init__(self, progress=None) -> None:
        self.timings: dict[str, float] = {}
        self.cpu_times: dict[str, float] = {}
        self.progress = progress

    @contextmanager
    def stage(self, name: str):
        if self.progress is not None:
            self.progress(name)
        t0, c0 = time.perf_counter(), time.process_time()
        yield
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
        self.cpu_times[name] = self.cpu_times.get(name, 0.0) + time.process_time() - c0

    def merge(self, other: "_Timer") -> None:
        for name, v in other.timings.items():
            self.timings[name] = self.timings.get(name, 0.0) + v
        for name, v in other.cpu_times.items():
            self.cpu_times[name] = self.cpu_times.get(name, 0.0) + v


def check_count(points: np.ndarray, name: str, min_points: int) -> None:
    if len(points) < min_points:
        raise DegenerateInputError(
            f"{name} cloud has {len(points)} points after equalisation; at least {min_points} are needed"
        )


def check_geometry(points: np.ndarray, name: str, min_extent: float) -> None:
    """Raise DegenerateInputError for point-like or collinear clouds (raw points)."""
    sub = points[:: max(1, len(points) // 20000)]
    centred = sub - sub.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False) / np.sqrt(len(sub))
    if s[0] < min_extent:
        raise DegenerateInputError(f"{name} cloud spans less than {min_extent:.3g} m: nothing to register")
    if s[1] < 1e-3 * s[0]:
        raise DegenerateInputError(f"{name} cloud is degenerate: all points lie on (or very near) a line")


class PreparedCloud:
    """One cloud processed once: what every pair it takes part in needs from it.

    Made by :meth:`Registrar.prepare`: SEM points and their features, the keypoints (a
    prefix of one seeded draw) and their UME descriptors with their Grassmann projection
    vectors, the raw points voxelised and indexed for ICP, and - on first use - its
    PC-FCHT source / target sides. Descriptors of later keypoints of the draw are
    computed when a pair first asks for them (:meth:`ensure_keypoints`). All coordinates
    are in the cloud's local frame ``x_local = x - origin``. Thread-safe.
    """

    def __init__(self, *, name: str, origin: np.ndarray, points: np.ndarray, features: np.ndarray,
                 keypoints_drawn: np.ndarray, icp: IcpCloud, coloring: str, config: RegistrationConfig,
                 n_raw: int, timings: dict[str, float], cpu_times: dict[str, float]):
        self.name = name
        self.origin = origin
        self.points = points
        self.features = features
        self.icp = icp
        self.coloring = coloring
        self.config = config
        self.n_raw = n_raw
        self.timings = timings
        self.cpu_times = cpu_times
        self._drawn = keypoints_drawn  # (n_keypoints, 3): the whole seeded draw
        self.n_described = 0
        self.keypoints = np.zeros((0, 3))
        self.keypoint_rank = np.zeros(0, np.int64)  # position of each (valid) keypoint in the draw
        self.descriptors = np.zeros((0, features.shape[1], 4))
        self.projections = np.zeros((0, features.shape[1] * (features.shape[1] + 1) // 2), np.float32)
        # PC-FCHT sides by (role, point count), built on first use
        self._selection: dict[tuple[str, int], Any] = {}
        self._lock = threading.RLock()

    def __getstate__(self) -> dict:
        # picklable (process pools, Ray's object store); the lock is per process
        with self._lock:
            state = self.__dict__.copy()
            state["_selection"] = dict(self._selection)
        del state["_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.RLock()

    @property
    def n_keypoints_drawn(self) -> int:
        return len(self._drawn)

    def __repr__(self) -> str:
        return (f"PreparedCloud({self.name!r}: {self.n_raw} raw, {len(self.points)} SEM points, "
                f"{len(self.keypoints)} of {self.n_described} keypoints described, coloring {self.coloring})")

    def ensure_keypoints(self, n: int) -> None:
        """Describe the first ``n`` keypoints of the draw (those not yet described)."""
        with self._lock:
            n = min(int(n), self.n_keypoints_drawn)
            if n <= self.n_described:
                return
            d = self.config.descriptor
            kp = self._drawn[self.n_described : n]
            c0 = time.process_time()
            H, ok = local_ume(self.points, self.features, kp, radius=d.radius, max_nn=d.max_nn, min_nn=d.min_nn,
                              rank_tol=d.rank_tol, seed=self.config.seed, index_offset=self.n_described)
            rank = np.arange(self.n_described, n)[ok]
            v = projection_vectors(grassmann_bases(H[ok])) if ok.any() else self.projections[:0]
            self.keypoints = np.concatenate([self.keypoints, kp[ok]])
            self.keypoint_rank = np.concatenate([self.keypoint_rank, rank])
            self.descriptors = np.concatenate([self.descriptors, H[ok]])
            self.projections = np.concatenate([self.projections, v])
            self.n_described = n
            self.cpu_times["descriptors"] = self.cpu_times.get("descriptors", 0.0) + time.process_time() - c0

    def with_keypoints(self, n: int) -> "PreparedCloud":
        """The same cloud as if prepared with ``n_keypoints = n`` (n <= the count drawn):
        the keypoints are a prefix of one seeded draw, so this is exact, not a re-draw.
        Shares every array (and the lazily built selection sides) with ``self``."""
        if n > self.n_keypoints_drawn:
            raise InputError(f"{self.name}: {n} keypoints asked, only {self.n_keypoints_drawn} were drawn")
        self.ensure_keypoints(n)
        with self._lock:
            keep = self.keypoint_rank < n
            view = copy.copy(self)  # (goes through __getstate__, which copies the dict: share it again)
            view._selection, view._lock = self._selection, self._lock
            view.keypoints, view.keypoint_rank = self.keypoints[keep], self.keypoint_rank[keep]
            view.descriptors, view.projections = self.descriptors[keep], self.projections[keep]
            view._drawn = self._drawn[:n]
            view.n_described = n
            view.config = self.config.with_overrides(**{"keypoints.n_keypoints": n})
        return view

    def selection_source(self, n_points: int | None = None) -> SelectionSource:
        """The PC-FCHT source side on ``n_points`` points (default ``selection.n_points``)."""
        return self._selection_side("source", prepare_selection_source, _SEL_SOURCE, n_points)

    def selection_target(self, n_points: int | None = None) -> SelectionTarget:
        """The PC-FCHT target side on ``n_points`` points (default ``selection.n_points``)."""
        return self._selection_side("target", prepare_selection_target, _SEL_TARGET, n_points)

    def _selection_side(self, role: str, prepare, tag: int, n_points: int | None):
        # built on first use, one per (role, point count: the first pass has its own); the
        # dict (and the lock) are shared with every with_keypoints view
        sel = self.config.selection
        n = int(n_points or sel.n_points)
        with self._lock:
            side = self._selection.get((role, n))
            if side is None:
                rng = np.random.default_rng([self.config.seed, tag])
                cfg = sel if n == sel.n_points else sel.model_copy(update={"n_points": n})
                side = self._selection[(role, n)] = prepare(self.points, self.selection_features(), cfg, rng)
            return side

    def selection_features(self):
        """The features the PC-FCHT scorer correlates (``selection.features``): the coloring's
        (an (N, M) array), or the geometric coloring's of the same SEM points - a function of
        point indices that computes only those rows (a side uses at most selection.n_points
        of the cloud's points; its time counts in the selection stage of the pair that builds
        the side first)."""
        cfg = self.config
        if cfg.selection.features == "coloring" or self.coloring == GeometricColoring.name:
            return self.features
        geometric = GeometricColoring(cfg.coloring.geometric_scales, seed=cfg.seed)
        return lambda idx: geometric(self.points, at=idx)


# stream tags of the per-cloud and per-pair random generators (all derived from config.seed)
_KEYPOINTS, _SEL_SOURCE, _SEL_TARGET, _MATCHING = 0xC0DE, 0x5E15, 0x5E17, 0x3A7C


class WeightsSettingsWarning(UserWarning):
    """A learned coloring runs with another SEM voxel or descriptor radius than its training's."""


class Registrar:
    """UMERegRobust registration with a fixed config and coloring.

    ``register(source, target)`` is the one call; for many pairs, ``prepare`` each cloud
    once (SEM, coloring, keypoints, descriptors, ICP index) and pass the
    :class:`PreparedCloud` objects to ``register`` - a cloud in k pairs is then prepared
    once, and a pair costs only matching, estimation, selection and refinement.

    Two passes (``keypoints.first_pass > 0``): the pair is first registered with the
    first ``first_pass`` keypoints and ``matching.first_pass_hypotheses`` hypotheses; when
    the top hypotheses agree (confidence >= ``selection.accept_confidence``) that answer
    stands, otherwise the pair is registered again with all ``n_keypoints`` keypoints and
    ``n_hypotheses`` hypotheses (descriptors of the extra keypoints are computed then).
    When that second pass's top hypotheses disagree too, a third pass over the same
    keypoints takes ``matching.third_pass_hypotheses`` hypotheses (by default every source
    keypoint's match), and the better-scored winner of the second and third passes counts.

    ``coloring`` may be one Coloring for both clouds or a ``(source, target)`` pair (the
    oracle coloring of the tests needs one pose per cloud). ``None`` picks it from
    ``config.coloring`` (learned weights when installed, else the geometric fallback).
    Thread-safe: prepared clouds may be shared between threads.
    """

    def __init__(self, config: RegistrationConfig, coloring: Coloring | tuple[Coloring, Coloring] | None = None):
        self.config = config
        if coloring is None:
            coloring = make_coloring(config.coloring, config.preset, config.seed)
        self.colorings = tuple(coloring) if isinstance(coloring, (tuple, list)) else (coloring, coloring)
        if len(self.colorings) != 2:
            raise InputError("coloring must be one Coloring or a (source, target) pair")
        for col in {id(c): c for c in self.colorings}.values():
            check = getattr(col, "mismatches", None)
            lines = check(config.sem.voxel_size, config.descriptor.radius) if callable(check) else []
            if lines:
                warnings.warn(WeightsSettingsWarning(
                    f"learned coloring used with other settings than it was trained with (preset "
                    f"{config.preset!r}): " + "; ".join(lines) + " - expect fewer registered pairs"), stacklevel=2)

    # ------------------------------------------------------------------ one cloud
    def prepare(self, cloud: Any, name: str = "cloud", role: str = "source", progress=None) -> PreparedCloud:
        """Process one cloud (array, path or Open3D cloud) for any number of pairs.

        ``role`` only picks which of a ``(source, target)`` coloring pair colours it.
        """
        if isinstance(cloud, PreparedCloud):
            self._check_compatible(cloud, name)
            return cloud
        if role not in ("source", "target"):
            raise InputError(f"role must be 'source' or 'target', got {role!r}")
        timer = _Timer(progress)
        with timer.stage("io"):
            raw = as_points(cloud, name=name)
        with _threads(self.config.n_threads):
            return self._prepare(raw, name, self.colorings[0 if role == "source" else 1], timer)

    def _first_pass(self) -> int:
        k = self.config.keypoints
        return k.first_pass if 0 < k.first_pass < k.n_keypoints else 0

    def _prepare(self, raw: np.ndarray, name: str, coloring: Coloring, timer: "_Timer") -> PreparedCloud:
        local, origin = self._equalize(raw, name, timer)
        with timer.stage("coloring"), _torch_threads(self.config.coloring.threads):
            features = self._color(local, origin, coloring)
        return self._finish(raw, name, local, origin, features, coloring, timer)

    def _prepare_two(self, raws: list[np.ndarray], names: list[str], colorings: list[Coloring],
                     timers: list["_Timer"]) -> list[PreparedCloud]:
        """Both clouds of a pair, each prepared in its own thread with one numba (and torch)
        thread, both at once: SEM, coloring, ICP index and descriptors (the numba kernels
        and the network release the GIL). The same clouds as two ``_prepare`` calls, in
        less time: the SEM of a scan is serial, and stage by stage with two threads each
        the cores waited at every parallel region's barrier (-8 % per pair, measured)."""
        # two threads only within the thread budget (n_threads, set by register as numba's)
        if self.config.coloring.threads != 1 or len(raws) != 2 or numba.get_num_threads() < 2:
            return [self._prepare(raw, name, col, t) for raw, name, col, t in zip(raws, names, colorings, timers)]
        from concurrent.futures import ThreadPoolExecutor

        def work(i: int) -> tuple[PreparedCloud, dict[str, float]]:
            numba.set_num_threads(1)  # per thread; the pool's threads end with this call
            own = _Timer()  # this thread's wall per stage (CPU seconds are process-wide: split below)
            local, origin = self._equalize(raws[i], names[i], own)
            t0 = time.perf_counter()
            with _torch_threads(1):
                features = self._color(local, origin, colorings[i])
            own.timings["coloring"] = time.perf_counter() - t0
            cloud = self._finish(raws[i], names[i], local, origin, features, colorings[i], own)
            return cloud, own.timings

        if timers[0].progress is not None:
            timers[0].progress("sem")
        c0, w0 = time.process_time(), time.perf_counter()
        with ThreadPoolExecutor(2) as pool:
            results = list(pool.map(work, range(2)))
        # the two clouds ran at once: split the section's wall and (process-wide) CPU seconds
        # between the clouds' stages by their own wall share, so stage times still add up
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        total = max(sum(sum(own.values()) for _, own in results), 1e-12)
        for t, (cloud, own) in zip(timers, results):
            for stage, w in own.items():
                t.timings[stage] = t.timings.get(stage, 0.0) + wall * w / total
                t.cpu_times[stage] = t.cpu_times.get(stage, 0.0) + cpu * w / total
            cloud.timings, cloud.cpu_times = dict(t.timings), dict(t.cpu_times)
        return [cloud for cloud, _ in results]

    def _equalize(self, raw: np.ndarray, name: str, timer: "_Timer") -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        check_geometry(raw, name, min_extent=cfg.sem.voxel_size)
        with timer.stage("sem"):
            sem_points = equalize(raw, cfg.sem, seed=cfg.seed)
        check_count(sem_points, name, cfg.min_points)
        origin = sem_points.mean(axis=0)
        return sem_points - origin, origin

    @staticmethod
    def _color(local: np.ndarray, origin: np.ndarray, coloring: Coloring) -> np.ndarray:
        features = np.asarray(coloring(local, origin=origin), dtype=np.float32)
        if features.shape[0] != len(local) or features.ndim != 2:
            raise ValueError(f"coloring {coloring!r} returned shape {features.shape} for {len(local)} points")
        if not np.all(np.isfinite(features)):
            raise ValueError(f"coloring {getattr(coloring, 'name', coloring)!r} returned non-finite features")
        return features

    def _finish(self, raw: np.ndarray, name: str, local: np.ndarray, origin: np.ndarray, features: np.ndarray,
                coloring: Coloring, timer: "_Timer") -> PreparedCloud:
        cfg = self.config
        seed = cfg.seed
        n_threads = cfg.n_threads or numba.get_num_threads()
        with timer.stage("keypoints"):
            # a prefix of one seeded permutation: the first n keypoints of a cloud prepared
            # with more are exactly the keypoints of one prepared with n (with_keypoints)
            n_kp = min(cfg.keypoints.n_keypoints, len(local))
            rng = np.random.default_rng([seed, _KEYPOINTS])
            drawn = local[rng.permutation(len(local))[:n_kp]]
        with timer.stage("refinement"):
            icp = prepare_icp(raw - origin, cfg.refinement.voxel_size, n_threads)
        cloud = PreparedCloud(name=name, origin=origin, points=local, features=features, keypoints_drawn=drawn,
                              icp=icp, coloring=getattr(coloring, "name", type(coloring).__name__), config=cfg,
                              n_raw=len(raw), timings={}, cpu_times={})
        with timer.stage("descriptors"):
            cloud.ensure_keypoints(self._first_pass() or n_kp)
        if len(cloud.keypoints) < 1 and cloud.n_described == n_kp:
            raise DegenerateInputError(
                f"no keypoint of the {name} cloud has a usable descriptor: it is too sparse or "
                f"featureless for R = {cfg.descriptor.radius} m"
            )
        cloud.timings, cloud.cpu_times = dict(timer.timings), dict(timer.cpu_times)
        return cloud

    # ------------------------------------------------------------------ one pair
    def register(self, source: Any, target: Any, progress=None, diagnostics: bool = False) -> RegistrationResult:
        """Register ``source`` into ``target`` (arrays, paths, Open3D clouds or
        :class:`PreparedCloud` objects from :meth:`prepare`).

        ``progress``: optional callable, called with each stage's name as it starts.
        ``result.timings`` holds the seconds of the work done in this call (a prepared
        cloud's own stage times are in ``result.info["prepare_timings"]``).
        ``diagnostics=True`` keeps every hypothesis, its scores and its match, and both
        prepared clouds in ``result.diagnostics`` (for failure analysis).
        """
        cfg = self.config
        timer = _Timer(progress)
        t_start = time.perf_counter()
        with _threads(cfg.n_threads):
            n_threads = cfg.n_threads or numba.get_num_threads()
            prepared: list[Any] = [source, target]
            todo = []  # (index, raw, name, coloring, timer) of the clouds still to prepare
            for i, (cloud, name) in enumerate(((source, "source"), (target, "target"))):
                if isinstance(cloud, PreparedCloud):
                    self._check_compatible(cloud, name)
                else:
                    ct = _Timer(progress)
                    with ct.stage("io"):
                        raw = as_points(cloud, name=name)
                    todo.append((i, raw, name, self.colorings[i], ct))
            if len(todo) == 2:
                made = self._prepare_two([x[1] for x in todo], [x[2] for x in todo], [x[3] for x in todo],
                                         [x[4] for x in todo])
            else:
                made = [self._prepare(raw, name, col, ct) for _, raw, name, col, ct in todo]
            for (i, *_, ct), cloud in zip(todo, made):
                prepared[i] = cloud
                timer.merge(ct)
            src, tgt = prepared
            if src.features.shape[1] != tgt.features.shape[1]:
                raise ValueError("source and target colorings have different feature dimensions")
            info: dict[str, Any] = {
                "n_raw": [src.n_raw, tgt.n_raw], "n_sem": [len(src.points), len(tgt.points)],
                "prepare_timings": [src.timings, tgt.timings],
            }
            first = self._first_pass()
            passes = []
            if first:
                sel = cfg.selection.model_copy(update={"coarse_points": cfg.selection.first_pass_coarse_points,
                                                       "fine_points": cfg.selection.first_pass_fine_points,
                                                       "n_points": cfg.selection.first_pass_n_points})
                passes.append(self._pair(src.with_keypoints(first), tgt.with_keypoints(first),
                                         cfg.matching.first_pass_hypotheses, timer, n_threads, sel))
            if not passes or passes[-1]["chosen"].confidence < cfg.selection.accept_confidence:
                n = cfg.keypoints.n_keypoints
                with timer.stage("descriptors"):
                    s_full = src.with_keypoints(min(n, src.n_keypoints_drawn))
                    t_full = tgt.with_keypoints(min(n, tgt.n_keypoints_drawn))
                if len(s_full.keypoints) < 1 or len(t_full.keypoints) < 1:
                    raise DegenerateInputError(
                        f"no keypoint has a usable descriptor (valid: source {len(s_full.keypoints)}, target "
                        f"{len(t_full.keypoints)}): the clouds are too sparse or featureless for "
                        f"R = {cfg.descriptor.radius} m")
                passes.append(self._pair(s_full, t_full, cfg.matching.n_hypotheses, timer, n_threads, cfg.selection))
                # a third pass with more hypotheses when the second's answers disagree too (only
                # when the second was capped by n_hypotheses: else it already had every match)
                n_second = len(passes[-1]["R"])
                if (passes[-1]["chosen"].confidence < cfg.selection.accept_confidence
                        and n_second >= cfg.matching.n_hypotheses
                        and min(cfg.matching.third_pass_hypotheses, len(s_full.keypoints)) > n_second):
                    passes.append(self._pair(s_full, t_full, cfg.matching.third_pass_hypotheses, timer, n_threads,
                                             cfg.selection, extend=passes[-1]))
            answer = _answer_index(passes)
            p = passes[answer]
            T_coarse, T_start, ranking = p["T_local_coarse"], p["T_local_coarse"], None
            if cfg.verification.enabled and (cfg.sensor_frame or cfg.verification.without_sensors) and (
                    len(passes) > 1 or passes[-1]["chosen"].confidence < cfg.selection.accept_confidence):
                with timer.stage("verification"):
                    answer, T_coarse, T_start, ranking, info["verification"] = _verify(
                        passes, answer, src, tgt, cfg, n_threads)
                p = passes[answer]
            info["passes"] = len(passes)
            info["answer_pass"] = answer + 1
            info["n_keypoints"] = p["n_keypoints"]
            with timer.stage("refinement"):
                T_local = refine_prepared(src.icp, tgt.icp, T_start, cfg.refinement, n_threads)
                info["signals"] = _signals(p, T_coarse, T_local, src, tgt, cfg, n_threads, ranking)
                fit = info["signals"][f"fitness@{cfg.refinement.max_correspondence:g}"]
                p_correct, verdict = assess(info["signals"], info["passes"], cfg)

        compose = lambda T: translation_T(tgt.origin) @ T @ translation_T(-src.origin)  # noqa: E731
        timer.timings["total"] = time.perf_counter() - t_start
        chosen = p["chosen"]
        score = float(chosen.scores[chosen.best]) if ranking is None else ranking["score"]
        confidence = float(chosen.confidence) if ranking is None else ranking["agreement"]
        info["match_dpf_median"] = float(np.median(p["d_pf"]))
        info["cpu_times"] = timer.cpu_times
        info["coloring"] = src.coloring
        diag = None
        if diagnostics:
            diag = {"R": p["R"], "t": p["t"], "scores": chosen.scores, "refined": chosen.refined,
                    "match_source": p["i_s"], "match_target": p["i_t"], "match_dpf": p["d_pf"],
                    "source": p["source"], "target": p["target"], "T_local_coarse": T_coarse,
                    "T_local": T_local, "passes": passes}
        return RegistrationResult(
            T_target_source=compose(T_local),
            T_target_source_coarse=compose(T_coarse),
            score=score,
            confidence=confidence,
            n_hypotheses=int(sum(len(q["R"]) for q in passes)),
            timings=timer.timings,
            fitness=fit,
            p_correct=p_correct,
            verdict=verdict,
            info=info,
            diagnostics=diag,
        )

    def _pair(self, src: PreparedCloud, tgt: PreparedCloud, n_hypotheses: int, timer: "_Timer",
              n_threads: int, selection: Any, extend: dict[str, Any] | None = None) -> dict[str, Any]:
        """Matching, estimation and selection of one pass; the coarse answer.

        ``extend``: an earlier pass on the same two clouds with fewer hypotheses (the third
        pass retrying the second). Its d_pF search, and the hypotheses and scores of the
        matches the two share, are reused: the seeded draws are nested, so the earlier
        pass's matches are the first ones of this pass (checked, not assumed). Same
        result as a pass from scratch, without repeating the search."""
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, _MATCHING, len(src.keypoints), len(tgt.keypoints)])
        same = (extend is not None and extend["source"] is src and extend["target"] is tgt
                and extend["scorer"].config == selection)
        with timer.stage("matching"):
            m = cfg.matching
            if same:
                found = extend["search"]
            else:
                if m.method == "hungarian" and len(src.projections) * len(tgt.projections) > 25_000_000:
                    warnings.warn("Hungarian matching on more than 5000 x 5000 descriptors is slow", stacklevel=3)
                found = search_matches(src.projections, tgt.projections, method=m.method, chunk_size=m.chunk_size,
                                       precision=m.precision, bf16_min_pairs=m.bf16_min_pairs)
            i_s, i_t, d_pf = draw_matches(found, n=n_hypotheses, temperature=m.temperature, rng=rng)
            if len(i_s) == 0:
                raise DegenerateInputError("no descriptor matches: nothing to hypothesise from")
        k = 0  # hypotheses shared with ``extend``: its matches are a prefix of these
        if same:
            k = len(extend["i_s"])
            if not (k <= len(i_s) and np.array_equal(i_s[:k], extend["i_s"]) and np.array_equal(i_t[:k], extend["i_t"])):
                k = 0
        with timer.stage("estimation"):
            R_new, t_new = rtume(src.descriptors[i_s[k:]], tgt.descriptors[i_t[k:]], src.keypoints[i_s[k:]],
                                 tgt.keypoints[i_t[k:]])
            R = np.concatenate([extend["R"], R_new]) if k else R_new
            t = np.concatenate([extend["t"], t_new]) if k else t_new
        with timer.stage("selection"):
            if k:
                scorer = extend["scorer"]
            else:
                scorer = FeatureCorrelationScorer.from_prepared(src.selection_source(selection.n_points),
                                                                tgt.selection_target(selection.n_points), selection)
            chosen = select(scorer, R, t, prior=extend["chosen"] if k else None)
        return {"R": R, "t": t, "i_s": i_s, "i_t": i_t, "d_pf": d_pf, "chosen": chosen, "source": src, "target": tgt,
                "T_local_coarse": make_T(R[chosen.best], t[chosen.best]), "search": found, "scorer": scorer,
                "n_keypoints": [len(src.keypoints), len(tgt.keypoints)]}

    def _check_compatible(self, cloud: PreparedCloud, name: str) -> None:
        mine, theirs = _preparation_fields(self.config), _preparation_fields(cloud.config)
        if mine != theirs:
            diff = sorted(k for k in mine if mine[k] != theirs.get(k))
            raise InputError(f"the prepared {name} cloud was made with other settings ({', '.join(diff)}); "
                             "prepare it with this Registrar")


def _answer_index(passes: list[dict[str, Any]]) -> int:
    """Index of the pass whose answer counts: the last one, or, after a third pass (a retry of
    the second with more hypotheses), the better-scored of the two (they score on the same
    selection sides, so their winners' fine scores compare; a tie goes to the third)."""
    if len(passes) < 3:
        return len(passes) - 1
    score = lambda q: float(q["chosen"].scores[q["chosen"].best])  # noqa: E731
    return 2 if score(passes[2]) >= score(passes[1]) else 1


def _verify(passes: list[dict[str, Any]], answer: int, src: PreparedCloud, tgt: PreparedCloud,
            cfg: RegistrationConfig, n_threads: int) -> tuple[int, np.ndarray, np.ndarray, dict | None, dict]:
    """Free-space verification (``umereg.verification``) of an unsure pair's answer.

    Candidates: the answer first, then the ``top_k`` best hypotheses by coarse score of each
    pass (a hypothesis two passes share counts once), all scored by the last pass's scorer.
    Returns the answer's pass index, its coarse hypothesis, the transform ICP starts from, the
    ranking evidence of a changed answer (None when it stays) and ``info["verification"]``."""
    from umereg.metrics import rre_deg, rte

    vcfg, sel = cfg.verification, cfg.selection
    picks = [(answer, passes[answer]["chosen"].best)]
    for q, pq in enumerate(passes):
        picks += [(q, int(j)) for j in np.argsort(-pq["chosen"].coarse, kind="stable")[: vcfg.top_k]]
    seen, cands = set(), []
    for q, j in picks:
        key = passes[q]["R"][j].tobytes() + passes[q]["t"][j].tobytes()
        if key not in seen:
            seen.add(key)
            cands.append((q, j))
    T0 = np.stack([make_T(passes[q]["R"][j], passes[q]["t"][j]) for q, j in cands])
    sensors = (-src.origin, -tgt.origin) if cfg.sensor_frame else (None, None)  # else: without_sensors
    v = verify(T0, src.icp, tgt.icp, passes[-1]["scorer"], *sensors, cfg.refinement.max_correspondence, vcfg,
               n_threads)
    q, j = cands[max(v.best, 0)]
    Tv = v.T_target_source
    tested = np.isfinite(Tv[:, 0, 0])  # (the answer first: the others only when it failed)
    e_r, e_t = np.full(len(Tv), np.inf), np.full(len(Tv), np.inf)
    e_r[tested] = rre_deg(Tv[tested, :3, :3], Tv[max(v.best, 0), :3, :3][None])
    e_t[tested] = rte(Tv[tested, :3, 3], Tv[max(v.best, 0), :3, 3][None])
    other = (e_r > sel.agree_rre_deg) | (e_t > sel.agree_rte_m)  # candidates that disagree with the winner
    # "changed": the answer is another one (outside the agreement box of the old answer, both after
    # the wide ICP); a winner inside it is the same answer, refined from a better start
    info = {"candidates": len(cands), "refined": int(tested.sum()), "passed": int(v.passed.sum()),
            "replaced": v.best > 0,
            "changed": bool(v.best > 0 and other[0]),
            "answer_violation": [float(v.violation[0]), float(v.violation_reverse[0])] if cfg.sensor_frame else None,
            "answer_interior": _shares(v.interior, 0),
            "chosen": None if v.best < 0 else {"pass": q + 1, "coarse_rank": int(np.sum(
                passes[q]["chosen"].coarse > passes[q]["chosen"].coarse[j])), "exact": float(v.exact[v.best]),
                "violation": [float(v.violation[v.best]), float(v.violation_reverse[v.best])] if cfg.sensor_frame
                else None, "interior": _shares(v.interior, v.best)}}
    if v.best <= 0:  # the answer stands (it won, or nothing passed): refined from its own hypothesis
        return answer, T0[0], T0[0], None, info
    # a replaced answer: its evidence against the candidates that disagree with it, after their ICP
    other &= v.passed  # (only those that passed are scored)
    pq = passes[q]
    ranking = {"score": float(v.exact[v.best]),
               "score_runner_up": float(v.exact[other].max()) if other.any() else 0.0,
               "agreement": float(agreement(pq["R"], pq["t"], j, pq["chosen"].refined[:10], sel.agree_rre_deg,
                                            sel.agree_rte_m))}
    return q, T0[v.best], Tv[v.best], ranking, info


def _shares(interior: np.ndarray | None, c: int) -> list[float] | None:
    """Candidate ``c``'s interior shares (``umereg.interior``) for the info, None when not measured."""
    if interior is None or not np.all(np.isfinite(interior[c])):
        return None
    return [float(x) for x in interior[c]]


def _signals(p: dict[str, Any], coarse: np.ndarray, T_local: np.ndarray, src: PreparedCloud, tgt: PreparedCloud,
             cfg: RegistrationConfig, n_threads: int, ranking: dict[str, float] | None = None) -> dict[str, float]:
    """Cheap evidence on whether the answer is right (inputs of a trust model): how the
    winner's score stands against the best hypothesis that disagrees with it, how far ICP
    moved the coarse answer ``coarse``, and how well the clouds lie on each other after it.
    ``ranking``: the score, runner-up score and agreement of an answer the verification
    chose (instead of the pass's own winner's)."""
    from umereg.metrics import rre_deg, rte

    chosen, R, t = p["chosen"], p["R"], p["t"]
    sel = cfg.selection
    best = chosen.best
    ranked = chosen.refined
    e_r = rre_deg(R[ranked], R[best][None])
    e_t = rte(t[ranked], t[best][None])
    other = ranked[(e_r > sel.agree_rre_deg) | (e_t > sel.agree_rte_m)]
    s_best = float(chosen.scores[best])
    s_other = float(chosen.scores[other[0]]) if len(other) else 0.0
    agree = float(chosen.confidence)
    if ranking is not None:
        s_best, s_other, agree = ranking["score"], ranking["score_runner_up"], ranking["agreement"]
    move_r = float(rre_deg(T_local[:3, :3][None], coarse[:3, :3][None])[0])
    move_t = float(np.linalg.norm(T_local[:3, 3] - coarse[:3, 3]))
    d = cfg.refinement.max_correspondence
    out = {
        "score": s_best, "score_runner_up": s_other,
        "score_margin": (s_best - s_other) / max(abs(s_best), 1e-12),
        "agreement": agree, "icp_move_deg": move_r, "icp_move_m": move_t,
        "n_keypoints_min": float(min(len(p["source"].keypoints), len(p["target"].keypoints))),
        "match_dpf_median": float(np.median(p["d_pf"])),
        "sem_points_ratio": float(min(len(src.points), len(tgt.points)) / max(len(src.points), len(tgt.points))),
    }
    out.update(alignment_stats(src.icp, tgt.icp, T_local, (d, 3 * d, 1.0), n_threads))
    rev = alignment_stats(tgt.icp, src.icp, np.linalg.inv(T_local), (d,), n_threads)
    out["fitness_reverse"] = rev[f"fitness@{d:g}"]
    from umereg.freespace import free_space

    if cfg.sensor_frame:  # single-viewpoint scans, each sensor at its input frame's origin
        out.update(free_space(src.icp.points, tgt.icp.points, T_local, -src.origin, -tgt.origin, d))
    return out


def _preparation_fields(cfg: RegistrationConfig) -> dict[str, Any]:
    """The config fields a PreparedCloud depends on (the rest act per pair). The keypoint
    count is not among them: a cloud describes more keypoints of its draw on demand."""
    sel = cfg.selection
    return {
        "seed": cfg.seed, "min_points": cfg.min_points, "sem": cfg.sem, "coloring": cfg.coloring,
        "descriptor": cfg.descriptor, "refinement.voxel_size": cfg.refinement.voxel_size,
        "selection.prepare": (sel.source_voxel, sel.target_voxel, sel.field_cell, sel.n_points, sel.k, sel.sigma,
                              sel.variation_k, sel.features),
    }


Pipeline = Registrar  # the name used before prepared clouds existed
