"""Scenes of fragments and 3DMatch-style fragment pairs with ground truth and overlap.

Conventions (the same as 3DMatch's ``gt.log``, see ``umereg.datasets.threedmatch``):
a pair ``(i, j)`` with ``i < j`` has target fragment ``i`` and source fragment ``j``, and
``T_target_source = inv(T_world_i) @ T_world_j`` maps points of ``cloud_bin_j`` into the
frame of ``cloud_bin_i``.

Overlap: after the ground-truth alignment, the fraction of the points of the **smaller**
fragment (fewer points) that have a point of the other fragment within ``radius``
(default 3.75 cm = 1.5 x the 2.5 cm voxel). It is symmetric in the two fragments. 3DMatch
pairs have overlap > 30 %, 3DLoMatch pairs 10-30 %.
:func:`overlap_ratio` gives the one-directional fraction (source points within ``radius``
of the target) for other conventions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from umereg.errors import InputError
from umereg.sim.indoor.camera import DepthCamera, get_camera
from umereg.sim.indoor.fragments import Fragment, make_fragments
from umereg.sim.indoor.room import IndoorScene, cached_scene
from umereg.sim.indoor.trajectory import generate_walk

OVERLAP_RADIUS = 0.0375


@dataclass(eq=False)
class FragmentPair:
    """A pair: target fragment ``i``, source fragment ``j``, ``T_target_source`` (4x4,
    maps source points into the target frame) and the overlap in [0, 1]."""

    i: int
    j: int
    T_target_source: np.ndarray
    overlap: float


@dataclass(eq=False, repr=False)
class SceneFragments:
    """The fragments of one simulated scan: the scene, the walk (``T_world_camera`` per
    frame), the camera, the fragments and the parameters and timings (s) that made them."""

    scene: IndoorScene
    poses: np.ndarray
    camera: DepthCamera
    fragments: list[Fragment]
    params: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        n = [len(f) for f in self.fragments]
        return (f"<SceneFragments scene {self.scene.seed}: {len(self.fragments)} fragments, "
                f"{min(n) if n else 0}-{max(n) if n else 0} points>")


def _check_nonneg_int(name, v, hi=2**63 - 1):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= hi:
        raise InputError(f"{name} must be a non-negative integer (at most {hi}), got {v!r}")
    return int(v)


def make_scene_fragments(scene_seed: int, n_fragments: int, *, seed: int = 0, n_rooms: int | None = None,
                         camera: "str | DepthCamera" = "kinect", frames_per_fragment: int = 50,
                         voxel_size: float = 0.025, min_views: int = 3, fusion: str = "tsdf",
                         step_m: float = 0.015, indices=None) -> SceneFragments:
    """Simulate a hand-held scan of scene ``scene_seed`` (``n_rooms``: see
    :func:`generate_scene`) with walk seed ``seed`` and fuse it into ``n_fragments``
    fragments of ``frames_per_fragment`` consecutive frames (3DMatch style).

    Fragment ``k`` depends only on (scene_seed, n_rooms, seed, the camera, the fusion
    parameters, frames_per_fragment, step_m) and ``k``, not on ``n_fragments`` (the walk is
    prefix-stable); ``indices`` computes only some of them.
    """
    scene_seed = _check_nonneg_int("scene_seed", scene_seed)
    seed = _check_nonneg_int("seed", seed)
    if isinstance(n_fragments, bool) or not isinstance(n_fragments, (int, np.integer)) or not 1 <= n_fragments <= 1000:
        raise InputError(f"n_fragments must be an integer in [1, 1000], got {n_fragments!r}")
    if isinstance(frames_per_fragment, bool) or not isinstance(frames_per_fragment, (int, np.integer)) or \
            not 1 <= frames_per_fragment <= 10000:
        raise InputError(f"frames_per_fragment must be an integer in [1, 10000], got {frames_per_fragment!r}")
    cam = get_camera(camera)
    t0 = time.perf_counter()
    scene = cached_scene(scene_seed, n_rooms)
    t1 = time.perf_counter()
    poses = generate_walk(scene, int(n_fragments) * int(frames_per_fragment), seed, step_m=step_m)
    t2 = time.perf_counter()
    frags = make_fragments(scene, poses, cam, frames_per_fragment=int(frames_per_fragment), seed=seed,
                           voxel_size=voxel_size, min_views=min_views, fusion=fusion, indices=indices)
    t3 = time.perf_counter()
    params = dict(scene_seed=scene_seed, seed=seed, n_rooms=scene.n_rooms, n_fragments=int(n_fragments),
                  frames_per_fragment=int(frames_per_fragment), voxel_size=float(voxel_size),
                  min_views=int(min_views), fusion=fusion, step_m=float(step_m))
    timings = dict(scene_s=t1 - t0, walk_s=t2 - t1, fragments_s=t3 - t2,
                   per_fragment_s=(t3 - t2) / max(len(frags), 1))
    return SceneFragments(scene=scene, poses=poses, camera=cam, fragments=frags, params=params, timings=timings)


def _check_points(name, p):
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise InputError(f"{name} must be a finite (N, 3) array, got shape {p.shape}")
    return p


def overlap_ratio(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray,
                  radius: float = OVERLAP_RADIUS) -> float:
    """Fraction of the ``source`` points (N, 3) that, moved by ``T_target_source``, have a
    ``target`` point (M, 3) within ``radius`` m (one-directional)."""
    src = _check_points("source", source)
    tgt = _check_points("target", target)
    T = np.asarray(T_target_source, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"T_target_source must be a finite 4x4 matrix, got shape {T.shape}")
    if not (isinstance(radius, (int, float, np.integer, np.floating)) and math.isfinite(radius) and radius > 0):
        raise InputError(f"radius must be a positive number of metres, got {radius!r}")
    if len(src) == 0 or len(tgt) == 0:
        return 0.0
    moved = src @ T[:3, :3].T + T[:3, 3]
    d, _ = cKDTree(tgt).query(moved, k=1, distance_upper_bound=float(radius))
    return float(np.mean(np.isfinite(d)))


def _as_fragments(fragments) -> list[Fragment]:
    if isinstance(fragments, SceneFragments):
        fragments = fragments.fragments
    fr = list(fragments)
    for f in fr:
        if not isinstance(f, Fragment):
            raise InputError(f"fragments must be Fragment objects (or a SceneFragments), got {type(f).__name__}")
    if len({f.index for f in fr}) != len(fr):
        raise InputError("fragment indices must be unique")
    return fr


def fragment_overlap(a: Fragment, b: Fragment, radius: float = OVERLAP_RADIUS, max_points: int = 20000) -> float:
    """Symmetric overlap of two fragments (see the module docstring); at most
    ``max_points`` (evenly strided) points of the smaller fragment are tested."""
    small, big = (a, b) if len(a) <= len(b) else (b, a)
    if len(small) == 0:
        return 0.0
    step = max(1, int(math.ceil(len(small) / max_points)))
    T = np.linalg.inv(big.T_world_fragment) @ small.T_world_fragment
    return overlap_ratio(small.points[::step], big.points, T, radius)


def fragment_pairs(fragments, min_overlap: float = 0.3, max_overlap: float = 1.0, *, radius: float = OVERLAP_RADIUS,
                   max_points: int = 20000) -> list[FragmentPair]:
    """All pairs ``(i < j)`` of ``fragments`` (a list of :class:`Fragment` or a
    :class:`SceneFragments`) with ``min_overlap < overlap <= max_overlap``, sorted by
    ``(i, j)``. ``T_target_source = inv(T_world_i) @ T_world_j`` maps fragment ``j`` (source)
    into fragment ``i`` (target), as in 3DMatch's ``gt.log``. Overlap as in the module
    docstring, estimated on at most ``max_points`` points of the smaller fragment.

    Use ``(0.3, 1.0)`` for 3DMatch-style pairs and ``(0.1, 0.3)`` for 3DLoMatch-style ones.
    """
    fr = _as_fragments(fragments)
    for name, v in (("min_overlap", min_overlap), ("max_overlap", max_overlap)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not 0.0 <= v <= 1.0:
            raise InputError(f"{name} must be a number in [0, 1], got {v!r}")
    if min_overlap >= max_overlap:
        raise InputError(f"min_overlap ({min_overlap}) must be below max_overlap ({max_overlap})")
    if not (isinstance(radius, (int, float, np.integer, np.floating)) and math.isfinite(radius) and radius > 0):
        raise InputError(f"radius must be a positive number of metres, got {radius!r}")
    fr = sorted(fr, key=lambda f: f.index)
    # world bounding boxes for a cheap rejection of pairs that cannot overlap
    boxes = []
    trees = {}
    for f in fr:
        w = f.world_points()
        boxes.append((w.min(0) - radius, w.max(0) + radius) if len(w) else (np.full(3, np.inf), np.full(3, -np.inf)))
    out = []
    for a in range(len(fr)):
        for b in range(a + 1, len(fr)):
            fa, fb = fr[a], fr[b]
            lo = np.maximum(boxes[a][0], boxes[b][0])
            hi = np.minimum(boxes[a][1], boxes[b][1])
            if np.any(lo > hi) or len(fa) == 0 or len(fb) == 0:
                ov = 0.0
            else:
                small, big = (fa, fb) if len(fa) <= len(fb) else (fb, fa)
                step = max(1, int(math.ceil(len(small) / max_points)))
                T = np.linalg.inv(big.T_world_fragment) @ small.T_world_fragment
                q = small.points[::step] @ T[:3, :3].T + T[:3, 3]
                if big.index not in trees:
                    trees[big.index] = cKDTree(big.points)
                d, _ = trees[big.index].query(q, k=1, distance_upper_bound=float(radius))
                ov = float(np.mean(np.isfinite(d)))
            if min_overlap < ov <= max_overlap:
                T_ij = np.linalg.inv(fa.T_world_fragment) @ fb.T_world_fragment
                out.append(FragmentPair(i=fa.index, j=fb.index, T_target_source=T_ij, overlap=ov))
    return out
