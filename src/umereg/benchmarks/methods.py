"""Registration methods the benchmark runner can call, pluggable by name.

A method is a callable ``fn(source (N, 3), target (M, 3), options: dict) ->
(T_target_source 4x4, extras: dict)``. ``options`` is what the method's ``resolve``
returned for the user's options (saved as the run's ``config.json``) plus
``n_threads`` (the threads this worker may use). ``extras`` may carry

* ``T_coarse`` (4x4): the estimate before refinement (the runner reports its errors too);
* ``correspondences``: ``(source_points (K, 3), target_points (K, 3))`` putative matches
  in the input frames (the runner reports their inlier ratio under the ground truth);
* any JSON-able diagnostics (scores, timings, counts).

Register your own with ``register_method("name", fn, resolve=...)``. For
``--workers > 1`` the function must be importable (a module-level function), because
each worker process receives the method by pickling.

Built in:

* ``umereg`` — the UMERegRobust pipeline (``umereg.Pipeline``); options ``preset``,
  ``coloring`` (auto | geometric | learned), ``overrides`` (config fields).
* ``fpfh-ransac`` — FPFH + RANSAC + ICP with Open3D (``pip install 'umereg[open3d]'``).
* ``kiss-matcher`` — KISS-Matcher (Lim et al., ICRA 2025: Faster-PFH, ROBIN graph pruning,
  GNC solver) + point-to-point ICP with small_gicp (``pip install 'umereg[kiss]'``).
* ``identity`` — returns the identity (for tests and as a floor).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from umereg.errors import InputError

MethodFn = Callable[[np.ndarray, np.ndarray, dict], tuple[np.ndarray, dict]]


def _identity_resolve(options: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in options.items() if k != "n_threads"}


@dataclass(frozen=True)
class Method:
    name: str
    fn: MethodFn
    resolve: Callable[[dict[str, Any]], dict[str, Any]] = _identity_resolve
    description: str = ""

    def __call__(self, source: np.ndarray, target: np.ndarray, options: dict[str, Any]) -> tuple[np.ndarray, dict]:
        return self.fn(source, target, options)


METHODS: dict[str, Method] = {}


def register_method(
    name: str,
    fn: MethodFn,
    resolve: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    description: str = "",
) -> Method:
    """Add (or replace) a method in the registry and return it."""
    m = Method(name, fn, resolve or _identity_resolve, description)
    METHODS[name] = m
    return m


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise InputError(f"unknown method {name!r}; available: {', '.join(sorted(METHODS))}")
    return METHODS[name]


# --------------------------------------------------------------------------- identity


def _identity(source: np.ndarray, target: np.ndarray, options: dict[str, Any]) -> tuple[np.ndarray, dict]:
    return np.eye(4), {}


# --------------------------------------------------------------------------- umereg


def _umereg_resolve(options: dict[str, Any]) -> dict[str, Any]:
    from umereg.config import preset as make_preset

    cfg = make_preset(options.get("preset") or "outdoor")
    over = dict(options.get("overrides") or {})
    if options.get("coloring"):
        over["coloring.kind"] = options["coloring"]
    if "seed" in options and options["seed"] is not None:
        over["seed"] = int(options["seed"])
    over.pop("n_threads", None)
    want_ir = over.pop("inlier_ratio", None)  # report the descriptor matches; default: indoor only
    cfg = cfg.with_overrides(**over)
    data = cfg.model_dump(mode="json")
    data["n_threads"] = 0  # set per worker at run time; not part of the run's identity
    out: dict[str, Any] = {"config": data}
    if bool(cfg.preset == "indoor" if want_ir is None else want_ir):
        out["inlier_ratio"] = True
    return out


_PIPELINES: dict[str, Any] = {}


def _umereg(source: np.ndarray, target: np.ndarray, options: dict[str, Any]) -> tuple[np.ndarray, dict]:
    import json
    import warnings

    from umereg.config import RegistrationConfig
    from umereg.pipeline import Pipeline

    cfg = RegistrationConfig.model_validate({**options["config"], "n_threads": int(options.get("n_threads", 0))})
    key = cfg.to_json()
    if key not in _PIPELINES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _PIPELINES.clear()
            _PIPELINES[key] = Pipeline(cfg)
    want_corr = bool(options.get("inlier_ratio"))
    res = _PIPELINES[key].register(source, target, diagnostics=want_corr)
    info = json.loads(json.dumps(res.info, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    extras = {
        "T_coarse": np.asarray(res.T_target_source_coarse),
        "score": float(res.score),
        "confidence": float(res.confidence),
        "fitness": float(res.fitness),
        "n_hypotheses": int(res.n_hypotheses),
        "timings": {k: float(v) for k, v in res.timings.items()},
        "info": info,
    }
    if want_corr:  # the answering pass's d_pF matches, keypoints back in the input frames
        d = res.diagnostics
        src, tgt = d["source"], d["target"]
        extras["correspondences"] = (src.keypoints[d["match_source"]] + src.origin,
                                     tgt.keypoints[d["match_target"]] + tgt.origin)
    return np.asarray(res.T_target_source, dtype=np.float64), extras


# --------------------------------------------------------------------------- FPFH + RANSAC


FPFH_DEFAULTS: dict[str, dict[str, Any]] = {
    # lengths are multiples of the voxel: normals 2x, FPFH 5x, RANSAC inlier 2x; ICP 2x then 2/3x
    "outdoor": {"voxel": 0.3},
    "indoor": {"voxel": 0.05},
    "object": {"voxel": 0.005},
}


@dataclass
class FPFHParams:
    voxel: float = 0.3
    normal_radius: float | None = None  # default 2 x voxel
    normal_max_nn: int = 30
    feature_radius: float | None = None  # default 5 x voxel
    feature_max_nn: int = 100
    ransac_distance: float | None = None  # default 2 x voxel
    ransac_n: int = 3
    mutual_filter: bool = True
    edge_length_check: float = 0.9
    max_iterations: int = 4_000_000
    confidence: float = 0.999
    icp_distances: tuple[float, ...] | None = None  # default (2 x voxel, 2/3 x voxel)
    icp_iterations: int = 100
    inlier_ratio: bool | None = None  # report putative matches (costs two 33-D NN searches); default: indoor only
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def resolved(self) -> dict[str, Any]:
        v = float(self.voxel)
        return {
            "voxel": v,
            "normal_radius": float(self.normal_radius or 2 * v),
            "normal_max_nn": int(self.normal_max_nn),
            "feature_radius": float(self.feature_radius or 5 * v),
            "feature_max_nn": int(self.feature_max_nn),
            "ransac_distance": float(self.ransac_distance or 2 * v),
            "ransac_n": int(self.ransac_n),
            "mutual_filter": bool(self.mutual_filter),
            "edge_length_check": float(self.edge_length_check),
            "max_iterations": int(self.max_iterations),
            "confidence": float(self.confidence),
            "icp_distances": [float(x) for x in (self.icp_distances or (2 * v, 2 * v / 3))],
            "icp_iterations": int(self.icp_iterations),
            "inlier_ratio": bool(self.inlier_ratio),
            "seed": int(self.seed),
        }


def _resolve_params(method: str, defaults: dict[str, dict], params_cls, options: dict[str, Any],
                    ignore: frozenset = frozenset()) -> dict[str, Any]:
    """A baseline's options: its preset's defaults, the user's overrides (known fields only),
    the seed; validated by ``params_cls(...).resolved()``."""
    preset = options.get("preset") or "outdoor"
    if preset not in defaults:
        raise InputError(f"{method}: unknown preset {preset!r}; choose one of {', '.join(defaults)}")
    params = dict(defaults[preset])
    over = dict(options.get("overrides") or {})
    known = set(params_cls.__dataclass_fields__) - set(ignore)
    bad = [k for k in over if k not in known]
    if bad:
        raise InputError(f"{method}: unknown option(s) {bad}; known: {', '.join(sorted(known))}")
    params.update(over)
    if "seed" in options and options["seed"] is not None:
        params["seed"] = int(options["seed"])
    if params.get("inlier_ratio") is None:
        params["inlier_ratio"] = preset == "indoor"
    if isinstance(params.get("icp_distances"), (int, float)):
        params["icp_distances"] = (float(params["icp_distances"]),)
    try:
        return {"preset": preset, **params_cls(**params).resolved()}
    except (TypeError, ValueError) as exc:
        raise InputError(f"{method}: bad option ({exc})") from None


def _fpfh_resolve(options: dict[str, Any]) -> dict[str, Any]:
    return _resolve_params("fpfh-ransac", FPFH_DEFAULTS, FPFHParams, options, ignore=frozenset({"extra"}))


def _open3d():
    try:
        import open3d as o3d
    except (ImportError, OSError) as exc:
        hint = ""
        if "libusb" in str(exc):  # open3d(-cpu) 0.20 wheels link the system's libusb-1.0
            hint = "; open3d 0.20 needs the system's libusb-1.0 (apt-get install libusb-1.0-0), or pip install 'open3d-cpu<0.20'"
        raise InputError(
            f"the fpfh-ransac baseline needs Open3D: pip install 'umereg[open3d]' (import failed: {exc}){hint}"
        ) from None
    return o3d


def _feature_nn(A: np.ndarray, B: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Index of each row of A's nearest row of B (L2), by chunked GEMM (33-D kd-trees are slow)."""
    A32, B32 = np.asarray(A, np.float32), np.asarray(B, np.float32)
    bb = np.einsum("ij,ij->i", B32, B32)
    out = np.empty(len(A32), dtype=np.int64)
    for a in range(0, len(A32), chunk):
        d = bb[None, :] - 2.0 * (A32[a : a + chunk] @ B32.T)  # ||a||^2 is constant per row
        out[a : a + chunk] = np.argmin(d, axis=1)
    return out


def _fpfh_ransac(source: np.ndarray, target: np.ndarray, options: dict[str, Any]) -> tuple[np.ndarray, dict]:
    from umereg.geometry import voxel_downsample

    o3d = _open3d()
    p = options
    reg = o3d.pipelines.registration
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}
    t0, c0 = time.perf_counter(), time.process_time()

    def prep(points: np.ndarray):
        pts = voxel_downsample(points, p["voxel"])[0]
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=p["normal_radius"], max_nn=p["normal_max_nn"]))
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=p["feature_radius"],
                                                                               max_nn=p["feature_max_nn"]))
        return pts, pc, f

    ps, pcs, fs = prep(source)
    pt, pct, ft = prep(target)
    timings["features"] = time.perf_counter() - t0
    cpu["features"] = time.process_time() - c0

    corr = None
    if p["inlier_ratio"]:  # putative mutual nearest neighbours in feature space
        Fs, Ft = np.asarray(fs.data).T, np.asarray(ft.data).T
        nn_st, nn_ts = _feature_nn(Fs, Ft), _feature_nn(Ft, Fs)
        mutual = np.nonzero(nn_ts[nn_st] == np.arange(len(Fs)))[0]
        corr = (ps[mutual], pt[nn_st[mutual]])
        timings["matching"] = time.perf_counter() - t0 - timings["features"]
        cpu["matching"] = time.process_time() - c0 - cpu["features"]

    t1, c1 = time.perf_counter(), time.process_time()
    if hasattr(o3d.utility, "random") and hasattr(o3d.utility.random, "seed"):
        o3d.utility.random.seed(int(p["seed"]))
    d = p["ransac_distance"]
    res = reg.registration_ransac_based_on_feature_matching(
        pcs, pct, fs, ft, p["mutual_filter"], d,
        reg.TransformationEstimationPointToPoint(False), p["ransac_n"],
        [reg.CorrespondenceCheckerBasedOnEdgeLength(p["edge_length_check"]),
         reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(p["max_iterations"], p["confidence"]),
    )
    timings["ransac"] = time.perf_counter() - t1
    cpu["ransac"] = time.process_time() - c1
    T_coarse = np.asarray(res.transformation, dtype=np.float64).copy()
    t2, c2 = time.perf_counter(), time.process_time()
    T = T_coarse.copy()
    for dist in p["icp_distances"]:
        icp = reg.registration_icp(pcs, pct, dist, T, reg.TransformationEstimationPointToPoint(False),
                                   reg.ICPConvergenceCriteria(max_iteration=p["icp_iterations"]))
        T = np.asarray(icp.transformation, dtype=np.float64).copy()
    timings["refinement"] = time.perf_counter() - t2
    cpu["refinement"] = time.process_time() - c2
    timings["total"] = time.perf_counter() - t0
    cpu["total"] = time.process_time() - c0
    extras = {
        "T_coarse": T_coarse,
        "ransac_fitness": float(res.fitness),
        "ransac_inlier_rmse": float(res.inlier_rmse),
        "fitness": float(icp.fitness) if p["icp_distances"] else float(res.fitness),
        "n_points": [int(len(ps)), int(len(pt))],
        "timings": timings,
        "cpu_times": cpu,
    }
    if corr is not None:
        extras["correspondences"] = corr
    return T, extras


# --------------------------------------------------------------------------- KISS-Matcher + ICP


KISS_DEFAULTS: dict[str, dict[str, Any]] = {
    # outdoors the library's default voxel (KISSMatcherConfig(voxel_size=0.3)); indoor/object as fpfh-ransac
    "outdoor": {"voxel": 0.3},
    "indoor": {"voxel": 0.05},
    "object": {"voxel": 0.005},
}

KISS_ICP_TYPES = ("ICP", "PLANE_ICP", "GICP", "VGICP")


@dataclass
class KissParams:
    voxel: float = 0.3
    use_quatro: bool = False  # KISS-Matcher's yaw-only solver (vehicles on a plane); off: full 3-D rotation
    num_max_corr: int = 5000
    normal_r_gain: float = 3.0  # normal radius = gain x voxel (KISS-Matcher's defaults)
    fpfh_r_gain: float = 5.0
    robin_noise_bound_gain: float = 1.0
    solver_noise_bound_gain: float = 0.75
    thr_linearity: float = 1.0
    # ICP refinement with small_gicp, as umereg's: on the scans voxelised at icp_voxel, stages
    # (5, 2, 2/3) x voxel = (1.5, 0.6, 0.2) m outdoors; () = no refinement (KISS-Matcher alone)
    icp_distances: tuple[float, ...] | None = None
    icp_voxel: float | None = None  # default: voxel
    icp_iterations: int = 200
    icp_type: str = "ICP"
    inlier_ratio: bool | None = None  # report the putative matches; default: indoor only
    seed: int = 0  # unused (KISS-Matcher is deterministic); kept so --seed is accepted

    def resolved(self) -> dict[str, Any]:
        v = float(self.voxel)
        if not v > 0:
            raise ValueError(f"voxel must be > 0, got {v}")
        icp_type = str(self.icp_type).upper()
        if icp_type not in KISS_ICP_TYPES:
            raise ValueError(f"icp_type must be one of {', '.join(KISS_ICP_TYPES)}, got {self.icp_type!r}")
        dists = (5 * v, 2 * v, 2 * v / 3) if self.icp_distances is None else self.icp_distances
        return {
            "voxel": v,
            "use_quatro": bool(self.use_quatro),
            "num_max_corr": int(self.num_max_corr),
            "normal_r_gain": float(self.normal_r_gain),
            "fpfh_r_gain": float(self.fpfh_r_gain),
            "robin_noise_bound_gain": float(self.robin_noise_bound_gain),
            "solver_noise_bound_gain": float(self.solver_noise_bound_gain),
            "thr_linearity": float(self.thr_linearity),
            "icp_distances": [round(float(x), 9) for x in dists],
            "icp_voxel": float(self.icp_voxel or v),
            "icp_iterations": int(self.icp_iterations),
            "icp_type": icp_type,
            "inlier_ratio": bool(self.inlier_ratio),
            "seed": int(self.seed),
        }


def _kiss_resolve(options: dict[str, Any]) -> dict[str, Any]:
    return _resolve_params("kiss-matcher", KISS_DEFAULTS, KissParams, options)


def _kiss_matcher():
    try:
        import kiss_matcher
    except (ImportError, OSError) as exc:
        raise InputError(
            f"the kiss-matcher baseline needs the KISS-Matcher package: pip install 'umereg[kiss]' (import failed: {exc})"
        ) from None
    return kiss_matcher


def _kiss(source: np.ndarray, target: np.ndarray, options: dict[str, Any]) -> tuple[np.ndarray, dict]:
    """KISS-Matcher's global estimate, then multi-stage ICP (small_gicp) from it."""
    km = _kiss_matcher()
    p = options
    n_threads = max(1, int(options.get("n_threads") or 0) or (os.cpu_count() or 1))
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}
    t0, c0 = time.perf_counter(), time.process_time()
    src32 = np.ascontiguousarray(np.asarray(source)[:, :3], dtype=np.float32)
    tgt32 = np.ascontiguousarray(np.asarray(target)[:, :3], dtype=np.float32)
    cfg = km.KISSMatcherConfig(
        voxel_size=p["voxel"], use_voxel_sampling=True, use_quatro=p["use_quatro"], thr_linearity=p["thr_linearity"],
        num_max_corr=p["num_max_corr"], normal_r_gain=p["normal_r_gain"], fpfh_r_gain=p["fpfh_r_gain"],
        robin_noise_bound_gain=p["robin_noise_bound_gain"], solver_noise_bound_gain=p["solver_noise_bound_gain"],
    )
    matcher = km.KISSMatcher(cfg)
    sol = matcher.estimate(src32, tgt32)
    timings["kiss_matcher"] = time.perf_counter() - t0
    cpu["kiss_matcher"] = time.process_time() - c0
    # the library's own split of the estimate (seconds, wall)
    lib = {
        "voxelization": matcher.get_processing_time(),
        "features": matcher.get_extraction_time(),
        "matching": matcher.get_matching_time(),
        "rejection": matcher.get_rejection_time(),
        "solver": matcher.get_solver_time(),
    }
    for k, v in lib.items():
        timings[f"kiss_matcher.{k}"] = float(v)
    T_coarse = np.eye(4)
    T_coarse[:3, :3] = np.asarray(sol.rotation, dtype=np.float64).reshape(3, 3)
    T_coarse[:3, 3] = np.asarray(sol.translation, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(T_coarse)):
        T_coarse = np.eye(4)
    corr = None
    if p["inlier_ratio"]:
        ks, kt = matcher.get_keypoints_from_initial_matching()
        corr = (np.asarray(ks, dtype=np.float64).reshape(-1, 3), np.asarray(kt, dtype=np.float64).reshape(-1, 3))
    extras: dict[str, Any] = {
        "T_coarse": T_coarse.copy(),
        "valid": bool(sol.valid),
        "n_rotation_inliers": int(matcher.get_num_rotation_inliers()),
        "n_final_inliers": int(matcher.get_num_final_inliers()),
    }

    t1, c1 = time.perf_counter(), time.process_time()
    T = T_coarse.copy()
    if p["icp_distances"]:
        import small_gicp

        from umereg.geometry import voxel_downsample

        vs = p["icp_voxel"]
        s = np.ascontiguousarray(voxel_downsample(np.asarray(source, dtype=np.float64)[:, :3], vs)[0], dtype=np.float64)
        t = np.ascontiguousarray(voxel_downsample(np.asarray(target, dtype=np.float64)[:, :3], vs)[0], dtype=np.float64)
        for dist in p["icp_distances"]:
            res = small_gicp.align(t, s, T, registration_type=p["icp_type"], downsampling_resolution=vs,
                                   max_correspondence_distance=float(dist), max_iterations=p["icp_iterations"],
                                   num_threads=n_threads)
            T_new = np.asarray(res.T_target_source, dtype=np.float64)
            if np.all(np.isfinite(T_new)):
                T = T_new
        extras["icp_converged"] = bool(res.converged)
        extras["icp_iterations"] = int(res.iterations)
        extras["icp_inliers"] = int(res.num_inliers)
    timings["icp"] = time.perf_counter() - t1
    cpu["icp"] = time.process_time() - c1
    timings["total"] = time.perf_counter() - t0
    cpu["total"] = time.process_time() - c0
    extras.update(timings=timings, cpu_times=cpu)
    if corr is not None:
        extras["correspondences"] = corr
    return T, extras


register_method("identity", _identity, description="the identity transform (tests, floor)")
register_method("umereg", _umereg, _umereg_resolve, description="UMERegRobust pipeline (umereg.Pipeline)")
register_method("fpfh-ransac", _fpfh_ransac, _fpfh_resolve,
                description="FPFH + RANSAC (mutual filter) + ICP via Open3D")
register_method("kiss-matcher", _kiss, _kiss_resolve,
                description="KISS-Matcher (Faster-PFH, ROBIN, GNC) + ICP via small_gicp")
