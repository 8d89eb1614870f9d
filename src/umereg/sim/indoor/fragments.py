"""3DMatch-style fragments: fuse consecutive depth frames into one point cloud.

As in 3DMatch (Zeng et al. 2017), a fragment fuses ``frames_per_fragment`` (50)
consecutive frames of a scan. Each frame's depth is rendered with the sensor model and
back-projected with its **true** pose into the fragment frame, which is the camera frame
of the fragment's first frame (``T_world_fragment = T_world_camera[first]``); so the
ground truth between fragments is exact and all the noise is in the depth.

Fusion (``fusion="tsdf"``, the default) integrates the frames into a sparse TSDF volume
in the fragment frame (``tsdf_voxel`` 1.5 cm voxels, truncation ``tsdf_trunc`` 4.5 cm,
running-mean projective SDF, see ``_tsdf``), like the TSDF fusion 3DMatch used; this
averages the depth noise of the many views of a surface. The surface is the SDF's zero
crossing between voxels that at least ``min_views`` frames saw (a TSDF-style outlier
cleanup that removes most flying pixels), and the points are finally downsampled to one
point per ``voxel_size`` (2.5 cm) voxel (the voxel mean). ``fusion="mean"`` is a faster,
noisier alternative: the raw back-projected points of all frames binned into 2.5 cm voxels,
keeping each voxel's mean when ``min_views`` frames saw it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umereg.errors import InputError
from umereg.sim.indoor._tsdf import TSDFVolume
from umereg.sim.indoor.camera import DepthCamera, check_pose, depth_to_points, get_camera, render_depth

_OFF = np.int64(1 << 20)
TSDF_VOXEL = 0.015  # m
TSDF_TRUNC = 0.045  # m


@dataclass(eq=False, repr=False)
class Fragment:
    """One fused fragment.

    Attributes:
        index: fragment number in its scene (``cloud_bin_<index>``).
        points: (N, 3) float64 points in the fragment frame (m).
        T_world_fragment: (4, 4) pose of the fragment frame (= first camera of the fragment).
        frames: ``(first, stop)`` frame indices of the walk fused into it.
        n_views: (N,) number of frames that saw each point's voxel.
        raw_points: number of valid depth pixels fused.
    """

    index: int
    points: np.ndarray
    T_world_fragment: np.ndarray
    frames: tuple[int, int]
    n_views: np.ndarray
    raw_points: int = 0

    def __len__(self) -> int:
        return int(len(self.points))

    def world_points(self) -> np.ndarray:
        """The points in the world frame (N, 3)."""
        T = self.T_world_fragment
        return self.points @ T[:3, :3].T + T[:3, 3]

    def __repr__(self) -> str:
        return f"<Fragment {self.index}: {len(self.points)} points, frames {self.frames[0]}-{self.frames[1] - 1}>"


def _pack(keys: np.ndarray) -> np.ndarray:
    k = keys + _OFF
    return (k[:, 0] << np.int64(42)) | (k[:, 1] << np.int64(21)) | k[:, 2]


def fuse_points(clouds: list[np.ndarray], voxel_size: float = 0.025,
                min_views: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Voxel fusion of per-frame point clouds (each (n_k, 3), all in one frame).

    Returns ``(points (V, 3) float64, n_views (V,) int)``: per voxel of ``voxel_size`` m the
    mean of its points, for voxels seen by at least ``min_views`` clouds; sorted by voxel key
    (deterministic).
    """
    voxel_size = float(voxel_size)
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise InputError(f"voxel_size must be a positive number of metres, got {voxel_size}")
    if isinstance(min_views, bool) or not isinstance(min_views, (int, np.integer)) or min_views < 1:
        raise InputError(f"min_views must be a positive integer, got {min_views!r}")
    keys_l, sums_l, cnt_l = [], [], []
    for pts in clouds:
        if len(pts) == 0:
            continue
        kv = np.floor(pts / voxel_size).astype(np.int64)
        if np.abs(kv).max() >= _OFF:
            raise InputError("points too far from the fragment origin for voxel fusion")
        key = _pack(kv)
        u, inv = np.unique(key, return_inverse=True)
        s = np.stack([np.bincount(inv, weights=pts[:, a], minlength=len(u)) for a in range(3)], 1)
        keys_l.append(u)
        sums_l.append(s)
        cnt_l.append(np.bincount(inv, minlength=len(u)).astype(np.float64))
    if not keys_l:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    K = np.concatenate(keys_l)
    u, inv = np.unique(K, return_inverse=True)
    views = np.bincount(inv, minlength=len(u))
    S = np.concatenate(sums_l)
    C = np.bincount(inv, weights=np.concatenate(cnt_l), minlength=len(u))
    P = np.stack([np.bincount(inv, weights=S[:, a], minlength=len(u)) for a in range(3)], 1) / C[:, None]
    keep = views >= min_views
    return P[keep], views[keep]


def _check_fusion(fusion, tsdf_voxel, tsdf_trunc):
    if fusion not in ("tsdf", "mean"):
        raise InputError(f"fusion must be 'tsdf' or 'mean', got {fusion!r}")
    for name, v in (("tsdf_voxel", tsdf_voxel), ("tsdf_trunc", tsdf_trunc)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (
                math.isfinite(v) and 0.001 <= v <= 1.0):
            raise InputError(f"{name} must be a number of metres in [0.001, 1], got {v!r}")
    if tsdf_trunc < 2 * tsdf_voxel:
        raise InputError(f"tsdf_trunc ({tsdf_trunc}) must be at least twice tsdf_voxel ({tsdf_voxel})")


def voxel_mean(points: np.ndarray, values: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per ``voxel_size`` voxel (the mean of its points) and the max of ``values``
    per voxel; sorted by voxel key."""
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    kv = np.floor(points / voxel_size).astype(np.int64)
    if np.abs(kv).max() >= _OFF:
        raise InputError("points too far from the fragment origin for voxel fusion")
    u, inv = np.unique(_pack(kv), return_inverse=True)
    c = np.bincount(inv, minlength=len(u)).astype(np.float64)
    P = np.stack([np.bincount(inv, weights=points[:, a], minlength=len(u)) for a in range(3)], 1) / c[:, None]
    vmax = np.zeros(len(u), dtype=np.int64)
    np.maximum.at(vmax, inv, np.asarray(values, dtype=np.int64))
    return P, vmax


def make_fragment(scene, T_world_camera: np.ndarray, camera: "str | DepthCamera" = "kinect", *, index: int = 0,
                  first_frame: int = 0, seed: int = 0, voxel_size: float = 0.025, min_views: int = 3,
                  fusion: str = "tsdf", tsdf_voxel: float = TSDF_VOXEL, tsdf_trunc: float = TSDF_TRUNC) -> Fragment:
    """Fuse the frames at poses ``T_world_camera`` (k, 4, 4) into one fragment in the frame
    of the first camera (see the module docstring for ``fusion``, ``tsdf_voxel``,
    ``tsdf_trunc``, ``min_views``; lengths in metres). Frame ``first_frame + m`` is rendered
    with the generator ``default_rng([scene.seed, seed, first_frame + m, 0xCA3E])``, so a
    fragment depends only on its own frames."""
    cam = get_camera(camera)
    _check_fusion(fusion, tsdf_voxel, tsdf_trunc)
    voxel_size = float(voxel_size) if isinstance(voxel_size, (int, float, np.integer, np.floating)) and \
        not isinstance(voxel_size, bool) else float("nan")
    if not (math.isfinite(voxel_size) and 0.001 <= voxel_size <= 1.0):
        raise InputError(f"voxel_size must be a number of metres in [0.001, 1], got {voxel_size}")
    if isinstance(min_views, bool) or not isinstance(min_views, (int, np.integer)) or min_views < 1:
        raise InputError(f"min_views must be a positive integer, got {min_views!r}")
    Ts = np.asarray(T_world_camera, dtype=np.float64)
    if Ts.ndim != 3 or Ts.shape[1:] != (4, 4) or len(Ts) < 1:
        raise InputError(f"T_world_camera must be (k, 4, 4) with k >= 1, got {Ts.shape}")
    T_wf = check_pose(Ts[0], "T_world_camera[0]")
    T_fw = np.linalg.inv(T_wf)
    clouds = []
    raw = 0
    vol = TSDFVolume(tsdf_voxel, tsdf_trunc) if fusion == "tsdf" else None
    us, vs = cam.pixel_coords()
    for m, T in enumerate(Ts):
        rng = np.random.default_rng([int(scene.seed), int(seed), int(first_frame) + m, 0xCA3E])
        depth = render_depth(scene, T, cam, rng)
        T_fc = T_fw @ check_pose(T, f"T_world_camera[{m}]")
        raw += int(np.count_nonzero(depth))
        if vol is not None:
            vol.integrate(depth, us, vs, cam.fx, cam.fy, cam.cx, cam.cy, T_fc, cam.stride)
        else:
            pc = depth_to_points(depth, cam)
            clouds.append(pc @ T_fc[:3, :3].T + T_fc[:3, 3])
    if vol is not None:
        surf, sv = vol.extract(min(int(min_views), len(Ts)))
        pts, views = voxel_mean(surf, sv, voxel_size)
    else:
        pts, views = fuse_points(clouds, voxel_size, min(int(min_views), len(Ts)))
    return Fragment(index=int(index), points=pts, T_world_fragment=T_wf, frames=(int(first_frame),
                                                                                 int(first_frame) + len(Ts)),
                    n_views=views, raw_points=int(raw))


def make_fragments(scene, T_world_camera: np.ndarray, camera: "str | DepthCamera" = "kinect", *,
                   frames_per_fragment: int = 50, seed: int = 0, voxel_size: float = 0.025, min_views: int = 3,
                   fusion: str = "tsdf", tsdf_voxel: float = TSDF_VOXEL, tsdf_trunc: float = TSDF_TRUNC,
                   indices=None) -> list[Fragment]:
    """Cut a walk (n, 4, 4) into consecutive blocks of ``frames_per_fragment`` frames and fuse
    each block (see :func:`make_fragment`); a last incomplete block is dropped. ``indices``
    selects fragments (default: all)."""
    Ts = np.asarray(T_world_camera, dtype=np.float64)
    if Ts.ndim != 3 or Ts.shape[1:] != (4, 4):
        raise InputError(f"T_world_camera must be (n, 4, 4), got {Ts.shape}")
    if isinstance(frames_per_fragment, bool) or not isinstance(frames_per_fragment, (int, np.integer)) or \
            not 1 <= frames_per_fragment <= 10000:
        raise InputError(f"frames_per_fragment must be an integer in [1, 10000], got {frames_per_fragment!r}")
    n = len(Ts) // frames_per_fragment
    idx = range(n) if indices is None else [int(i) for i in indices]
    out = []
    for i in idx:
        if not 0 <= i < n:
            raise InputError(f"fragment index {i} out of range (the walk holds {n} fragments)")
        a = i * frames_per_fragment
        out.append(make_fragment(scene, Ts[a:a + frames_per_fragment], camera, index=i, first_frame=a, seed=seed,
                                 voxel_size=voxel_size, min_views=min_views, fusion=fusion, tsdf_voxel=tsdf_voxel,
                                 tsdf_trunc=tsdf_trunc))
    return out
