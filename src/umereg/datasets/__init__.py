"""Registration datasets behind one small protocol (``Pair``, ``PairDataset``).

Loaders:

* ``KittiOdometry`` (KITTI odometry layout + SemanticKITTI poses) and
  ``nuscenes_layout`` (the nuScenes export to that layout); ``KittiOdometry.pairs`` for
  pose-derived pairs.
* ``load_umeregrobust_list`` (``{name}_metadata.npy`` + ``{name}_gt_tforms.npy``),
  ``load_fcgf_pickle`` (``kitti_10m_fcgf/*.pkl``), ``load_loop_closure_list``.
* ``load_3dmatch`` (``gt.log``), ``load_3dmatch_pickle`` (GeoTransformer pickles).
* ``load_pair_list`` (generic text) and ``load_jsonl`` (what ``make-benchmark`` writes).
* ``open_pairs`` picks the loader of a list file by its format.

Every loader returns a ``PairList``; every pair's ``T_target_source`` maps its source
into its target frame whatever the list's own convention.
"""

from __future__ import annotations

from pathlib import Path

from umereg.datasets.base import Pair, PairDataset, PairList, PointsFile, read_points_file
from umereg.datasets.kitti import (
    KittiOdometry,
    is_loop_closure_list,
    load_fcgf_pickle,
    load_loop_closure_list,
    load_umeregrobust_list,
    nuscenes_layout,
    read_kitti_calib,
    read_kitti_poses,
    relative_transform,
    velodyne_poses,
)
from umereg.datasets.lists import load_jsonl, load_pair_list, pair_record, write_jsonl, write_pair_list
from umereg.datasets.threedmatch import load_3dmatch, load_3dmatch_pickle, read_gt_log
from umereg.errors import InputError

__all__ = [
    "KittiOdometry",
    "Pair",
    "PairDataset",
    "PairList",
    "PointsFile",
    "is_loop_closure_list",
    "load_3dmatch",
    "load_3dmatch_pickle",
    "load_fcgf_pickle",
    "load_jsonl",
    "load_loop_closure_list",
    "load_pair_list",
    "load_umeregrobust_list",
    "nuscenes_layout",
    "open_pairs",
    "pair_record",
    "read_gt_log",
    "read_kitti_calib",
    "read_kitti_poses",
    "read_points_file",
    "relative_transform",
    "velodyne_poses",
    "write_jsonl",
    "write_pair_list",
]


def open_pairs(path: str | Path, base: str | Path | None = None, odometry: KittiOdometry | None = None, gt: str = "list") -> PairList:
    """Load any supported list file, choosing the loader by its format.

    ``.jsonl`` and generic ``.txt`` lists resolve relative paths against ``base``;
    KITTI-only formats (UMERegRobust ``.npy``, FCGF ``.pkl``, loop-closure ``.txt``) need
    ``odometry`` for the scan paths (and for ``gt="poses"``).
    """
    path = Path(path)
    name = path.name
    if not path.exists():
        raise InputError(f"benchmark list {path} does not exist")

    def need_odo() -> KittiOdometry:
        if odometry is None:
            raise InputError(f"{path} indexes KITTI-layout frames: give the dataset root (--root)")
        return odometry

    if name.endswith(".jsonl"):
        return load_jsonl(path, base)
    if name.endswith("_metadata.npy") or name.endswith("_gt_tforms.npy"):
        return load_umeregrobust_list(need_odo(), path, gt=gt)
    if name.endswith(".pkl"):
        import pickle

        with open(path, "rb") as fh:
            first = pickle.load(fh)  # noqa: S301
        if first and isinstance(first, list) and isinstance(first[0], dict) and "scene_name" in first[0]:
            if base is None:
                raise InputError(f"{path} indexes 3DMatch fragments: give the fragments root (--root)")
            return load_3dmatch_pickle(base, path)
        return load_fcgf_pickle(need_odo(), path, gt=gt)
    if name.endswith("gt.log"):
        if base is None:
            raise InputError(f"{path} indexes 3DMatch fragments: give the fragments root (--root)")
        return load_3dmatch(base, path.parent)
    if is_loop_closure_list(path):
        return load_loop_closure_list(need_odo(), path, gt=gt)
    return load_pair_list(path, base)
