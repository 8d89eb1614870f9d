"""The registration pipeline: composes the stages, data flowing one way.

    SEM -> coloring -> keypoints -> UME descriptors -> d_pF matching -> RTUME
        -> PC-FCHT selection -> ICP refinement

Precision: each cloud is equalised in its own frame (float64), then centred on the mean
of its SEM points; every later stage works in those local frames, and the final transform
is composed back, T_target_source = T(c_t) T_local T(-c_s). Coordinates 10^6 m from the
origin (UTM) therefore lose nothing.

Nothing here reads ground truth or semantic labels.
"""

from __future__ import annotations

import time
import warnings
from contextlib import contextmanager
from typing import Any

import numba
import numpy as np
import torch

from umereg.sem import equalize
from umereg.coloring.base import Coloring
from umereg.coloring.factory import make_coloring
from umereg.config import RegistrationConfig
from umereg.errors import DegenerateInputError, InputError
from umereg.estimation import rtume
from umereg.geometry import make_T, translation_T
from umereg.inputs import as_points
from umereg.matching import match
from umereg.refinement import fitness, refine
from umereg.result import RegistrationResult
from umereg.selection import FeatureCorrelationScorer, select
from umereg.ume.descriptors import local_ume
from umereg.ume.distance import grassmann_bases, projection_vectors


@contextmanager
def _threads(n: int):
    """Run numba and torch with ``n`` threads (0 = leave as is)."""
    if n <= 0:
        yield
        return
    old_nb, old_torch = numba.get_num_threads(), torch.get_num_threads()
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    torch.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(old_nb)
        torch.set_num_threads(old_torch)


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


class Pipeline:
    """UMERegRobust registration with a fixed config and coloring.

    ``coloring`` may be one Coloring for both clouds or a ``(source, target)`` pair (the
    oracle coloring of the tests needs one pose per cloud). ``None`` picks it from
    ``config.coloring`` (learned weights when installed, else the geometric fallback).
    """

    def __init__(self, config: RegistrationConfig, coloring: Coloring | tuple[Coloring, Coloring] | None = None):
        self.config = config
        if coloring is None:
            coloring = make_coloring(config.coloring, config.preset, config.seed)
        self.colorings = tuple(coloring) if isinstance(coloring, (tuple, list)) else (coloring, coloring)
        if len(self.colorings) != 2:
            raise InputError("coloring must be one Coloring or a (source, target) pair")

    # ------------------------------------------------------------------ stages
    def _prepare(self, raw: np.ndarray, name: str, coloring: Coloring, timer: _Timer, seed: int):
        cfg = self.config
        check_geometry(raw, name, min_extent=cfg.sem.voxel_size)
        with timer.stage("sem"):
            sem_points = equalize(raw, cfg.sem, seed=seed)
        check_count(sem_points, name, cfg.min_points)
        origin = sem_points.mean(axis=0)
        local = sem_points - origin
        with timer.stage("coloring"):
            features = np.asarray(coloring(local, origin=origin), dtype=np.float32)
        if features.shape[0] != len(local) or features.ndim != 2:
            raise ValueError(f"coloring {coloring!r} returned shape {features.shape} for {len(local)} points")
        if not np.all(np.isfinite(features)):
            raise ValueError(f"coloring {getattr(coloring, 'name', coloring)!r} returned non-finite features")
        return origin, local, features

    def register(self, source: Any, target: Any, progress=None) -> RegistrationResult:
        """Register ``source`` into ``target`` (arrays, paths, or Open3D clouds).

        ``progress``: optional callable, called with each stage's name as it starts.
        """
        cfg = self.config
        timer = _Timer(progress)
        t_start = time.perf_counter()
        rng = np.random.default_rng(cfg.seed)
        with timer.stage("io"):
            src_raw = as_points(source, name="source")
            tgt_raw = as_points(target, name="target")
        info: dict[str, Any] = {"n_raw": [len(src_raw), len(tgt_raw)]}
        with _threads(cfg.n_threads):
            n_threads = cfg.n_threads or numba.get_num_threads()
            c_s, src, f_s = self._prepare(src_raw, "source", self.colorings[0], timer, cfg.seed)
            c_t, tgt, f_t = self._prepare(tgt_raw, "target", self.colorings[1], timer, cfg.seed + 1)
            if f_s.shape[1] != f_t.shape[1]:
                raise ValueError("source and target colorings have different feature dimensions")
            info.update(n_sem=[len(src), len(tgt)], coloring=[getattr(c, "name", type(c).__name__) for c in self.colorings])

            with timer.stage("keypoints"):
                n_kp = min(cfg.keypoints.n_keypoints, len(src), len(tgt))
                kp_s = src[rng.choice(len(src), n_kp, replace=False)]
                kp_t = tgt[rng.choice(len(tgt), n_kp, replace=False)]
            with timer.stage("descriptors"):
                d = cfg.descriptor
                H_s, ok_s = local_ume(src, f_s, kp_s, radius=d.radius, max_nn=d.max_nn, min_nn=d.min_nn,
                                      rank_tol=d.rank_tol, seed=cfg.seed)
                H_t, ok_t = local_ume(tgt, f_t, kp_t, radius=d.radius, max_nn=d.max_nn, min_nn=d.min_nn,
                                      rank_tol=d.rank_tol, seed=cfg.seed + 1)
                kp_s, H_s = kp_s[ok_s], H_s[ok_s]
                kp_t, H_t = kp_t[ok_t], H_t[ok_t]
                info["n_keypoints"] = [int(ok_s.sum()), int(ok_t.sum())]
                if len(H_s) < 1 or len(H_t) < 1:
                    raise DegenerateInputError(
                        f"no keypoint has a usable descriptor (valid: source {len(H_s)}, target {len(H_t)}): "
                        f"the clouds are too sparse or featureless for R = {d.radius} m"
                    )
                v_s = projection_vectors(grassmann_bases(H_s))
                v_t = projection_vectors(grassmann_bases(H_t))
            with timer.stage("matching"):
                m = cfg.matching
                if m.method == "hungarian" and len(v_s) * len(v_t) > 25_000_000:
                    warnings.warn("Hungarian matching on more than 5000 x 5000 descriptors is slow", stacklevel=2)
                i_s, i_t, d_pf = match(v_s, v_t, method=m.method, n=m.n_hypotheses, temperature=m.temperature,
                                       chunk_size=m.chunk_size, precision=m.precision, rng=rng)
                if len(i_s) == 0:
                    raise DegenerateInputError("no descriptor matches: nothing to hypothesise from")
            with timer.stage("estimation"):
                R, t = rtume(H_s[i_s], H_t[i_t], kp_s[i_s], kp_t[i_t])
            with timer.stage("selection"):
                scorer = FeatureCorrelationScorer(src, f_s, tgt, f_t, cfg.selection, rng)
                chosen = select(scorer, R, t)
                T_local_coarse = make_T(R[chosen.best], t[chosen.best])
            with timer.stage("refinement"):
                T_local = refine(src_raw - c_s, tgt_raw - c_t, T_local_coarse, cfg.refinement, n_threads)
                fit = fitness(src_raw - c_s, tgt_raw - c_t, T_local, cfg.refinement.voxel_size,
                              cfg.refinement.max_correspondence)

        compose = lambda T: translation_T(c_t) @ T @ translation_T(-c_s)  # noqa: E731
        timer.timings["total"] = time.perf_counter() - t_start
        info["match_dpf_median"] = float(np.median(d_pf))
        info["cpu_times"] = timer.cpu_times
        info["coloring"] = getattr(self.colorings[0], "name", type(self.colorings[0]).__name__)
        return RegistrationResult(
            T_target_source=compose(T_local),
            T_target_source_coarse=compose(T_local_coarse),
            score=float(chosen.scores[chosen.best]),
            confidence=float(chosen.confidence),
            n_hypotheses=int(len(R)),
            timings=timer.timings,
            fitness=fit,
            info=info,
        )
