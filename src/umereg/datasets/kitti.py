"""KITTI odometry layout (and the nuScenes export to it) and the KITTI pair lists.

Layout (``root``)::

    sequences/XX/velodyne/NNNNNN.bin     float32 N x 4 (x y z intensity), sensor frame
    sequences/XX/calib.txt               with a ``Tr:`` line (velodyne -> camera 0)
    poses/XX.txt                         or sequences/XX/poses.txt, or a separate poses dir

Poses are SemanticKITTI's (camera-0 frame, one 3x4 row-major matrix per line). The
velodyne pose of frame i and the ground truth of a pair are

    T_velo_i = inv(Tr) . P_i . Tr          T_j_i = inv(T_velo_j) . T_velo_i

so ``T_j_i`` maps frame i's points (source) into frame j (target).

The nuScenes export uses the same layout with ``<log>`` sequence names, ``.pcd.bin``
(float32 N x 5) or ``.bin`` scans, and LiDAR poses (world <- lidar): without a
``calib.txt`` ``Tr`` is the identity.

List formats read here (each entry's transform direction checked against the real scans
in the tests):

* UMERegRobust ``{name}_metadata.npy`` (N, 3) ``[seq, src, tgt]`` (strings for nuScenes)
  and ``{name}_gt_tforms.npy`` (N, 4, 4): T maps src into tgt.
* FCGF / GeoTransformer ``kitti_10m_fcgf/*.pkl``: dicts with ``seq_id, frame0, frame1,
  transform``; ``transform`` maps pcd1 / frame1 (source) into pcd0 / frame0 (target).
* KITTI loop-closure lists: header ``seq i seq_db j mot1..``, then ``seq i seq_db j`` + 16
  numbers; T maps frame i (source) into frame j (target).
"""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path
from typing import Any, Iterable, Literal, Sequence

import numpy as np

from umereg.datasets.base import Pair, PairList, PointsFile, read_pair_pickle
from umereg.errors import InputError
from umereg.geometry import invert_T

SCAN_SUFFIXES = (".bin", ".pcd.bin", ".npy", ".ply", ".pcd")


def read_kitti_calib(path: str | Path) -> np.ndarray:
    """The 4x4 ``Tr`` (velodyne -> camera 0) of a KITTI ``calib.txt``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"calibration file {path} does not exist")
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            vals = np.array(rest.split(), dtype=np.float64)
            if vals.size != 12:
                raise InputError(f"{path}: the Tr line must hold 12 numbers, it holds {vals.size}")
            T = np.eye(4)
            T[:3] = vals.reshape(3, 4)
            return T
    raise InputError(f"{path} has no 'Tr:' line")


def read_pairs_table(path: str | Path) -> list[tuple[str, str, str, np.ndarray]]:
    """Rows ``seq src tgt ... T(3x4, columns 5-16)`` of a ``pairs.txt`` table (the layout of
    ``../shared/data/kitti/pairs.txt``) as ``(seq, src, tgt, T_target_source)``; ``#`` lines skipped."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path} does not exist")
    out = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) < 17:
            raise InputError(f"{path}:{ln}: expected seq, src, tgt and a 3x4 transform in columns 5-16")
        T = np.eye(4)
        T[:3, :4] = np.array([float(v) for v in parts[5:17]]).reshape(3, 4)
        out.append((parts[0], parts[1], parts[2], T))
    return out


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(F, 4, 4) poses of a KITTI / SemanticKITTI poses file (3x4 row-major per line)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"poses file {path} does not exist")
    try:
        vals = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(f"{path}: not a KITTI poses file ({exc})") from None
    if vals.shape[1] != 12:
        raise InputError(f"{path}: each pose line must hold 12 numbers, found {vals.shape[1]}")
    P = np.tile(np.eye(4), (len(vals), 1, 1))
    P[:, :3, :] = vals.reshape(-1, 3, 4)
    return P


def velodyne_poses(P: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """``T_velo_i = inv(Tr) . P_i . Tr`` for every pose."""
    return invert_T(Tr) @ P @ Tr


def relative_transform(T_world_src: np.ndarray, T_world_tgt: np.ndarray) -> np.ndarray:
    """``inv(T_world_tgt) . T_world_src``: maps source points into the target frame."""
    return invert_T(T_world_tgt) @ T_world_src


class KittiOdometry:
    """A KITTI-odometry-layout dataset with poses: scan paths and velodyne poses.

    Parameters
    ----------
    root:
        Folder holding ``sequences/``.
    poses_dir:
        Folder of ``XX.txt`` pose files when they are not in ``root/poses`` or
        ``root/sequences/XX/poses.txt``.
    calib:
        ``"file"`` (each sequence's ``calib.txt``; a missing file is an error),
        ``"identity"`` (poses are already sensor poses: the nuScenes export), ``"auto"``
        (the file when present, else identity) or a 4x4 ``Tr`` used for every sequence.
    name:
        Dataset name used in pair ids and reports.
    """

    def __init__(
        self,
        root: str | Path,
        poses_dir: str | Path | None = None,
        calib: Literal["file", "identity", "auto"] | np.ndarray = "file",
        name: str = "kitti",
    ):
        self.root = Path(root)
        if not (self.root / "sequences").is_dir():
            raise InputError(f"{self.root} is not a KITTI odometry layout: it has no 'sequences' folder")
        self.poses_dir = Path(poses_dir) if poses_dir is not None else None
        if self.poses_dir is not None and not self.poses_dir.is_dir():
            raise InputError(f"poses folder {self.poses_dir} does not exist")
        self.calib = calib
        self.name = name
        self._poses: dict[str, np.ndarray] = {}
        self._scan_dirs: dict[str, Path] = {}
        self._seq_names: dict[str, str] = {}
        self._suffixes: dict[str, str] = {}

    # ------------------------------------------------------------------ sequences
    @cached_property
    def sequences(self) -> list[str]:
        """Sequence names present under ``sequences/`` (sorted)."""
        return sorted(p.name for p in (self.root / "sequences").iterdir() if p.is_dir())

    def seq_name(self, seq: Any) -> str:
        """Normalise ``8`` / ``"8"`` / ``"08"`` to the folder name that exists."""
        key = str(seq)
        if key in self._seq_names:
            return self._seq_names[key]
        s = key
        if not (self.root / "sequences" / s).is_dir():
            s2 = f"{int(s):02d}" if s.isdigit() else None
            if s2 is None or not (self.root / "sequences" / s2).is_dir():
                raise InputError(f"sequence {seq!r} is not under {self.root / 'sequences'}")
            s = s2
        self._seq_names[key] = s
        return s

    def _scan_dir(self, seq: str) -> Path:
        if seq not in self._scan_dirs:
            base = self.root / "sequences" / seq
            for sub in ("velodyne", "lidar", "LIDAR_TOP"):
                if (base / sub).is_dir():
                    self._scan_dirs[seq] = base / sub
                    break
            else:
                raise InputError(f"{base} has no 'velodyne' folder")
        return self._scan_dirs[seq]

    def _suffix(self, seq: str) -> str:
        """The scan suffix of a sequence (its files share one; ``.bin`` when it holds none yet)."""
        if seq not in self._suffixes:
            found = ".bin"
            with os.scandir(self._scan_dir(seq)) as it:
                for entry in it:
                    name = entry.name
                    if name[:6].isdigit():
                        for suffix in sorted(SCAN_SUFFIXES, key=len, reverse=True):
                            if name.endswith(suffix):
                                found = suffix
                                break
                        break
            self._suffixes[seq] = found
        return self._suffixes[seq]

    def scan_path(self, seq: Any, frame: Any) -> Path:
        """Path of frame ``frame`` of ``seq`` (``NNNNNN`` + the sequence's scan suffix)."""
        seq = self.seq_name(seq)
        stem = f"{int(frame):06d}" if str(frame).isdigit() else str(frame)
        return self._scan_dir(seq) / f"{stem}{self._suffix(seq)}"

    def frames(self, seq: Any) -> list[int]:
        """Frame numbers whose scans exist."""
        d = self._scan_dir(self.seq_name(seq))
        out = set()
        for p in d.iterdir():
            stem = p.name.split(".")[0]
            if stem.isdigit():
                out.add(int(stem))
        return sorted(out)

    # ------------------------------------------------------------------ poses
    def poses_path(self, seq: str) -> Path:
        cands = []
        if self.poses_dir is not None:
            cands.append(self.poses_dir / f"{seq}.txt")
        cands += [self.root / "poses" / f"{seq}.txt", self.root / "sequences" / seq / "poses.txt"]
        for c in cands:
            if c.is_file():
                return c
        raise InputError(
            f"no poses for sequence {seq}: looked for {', '.join(str(c) for c in cands)}"
            " (pass the SemanticKITTI poses folder with --poses)"
        )

    def calib_Tr(self, seq: str) -> np.ndarray:
        if isinstance(self.calib, np.ndarray):
            return np.asarray(self.calib, dtype=np.float64)
        path = self.root / "sequences" / seq / "calib.txt"
        if self.calib == "identity" or (self.calib == "auto" and not path.is_file()):
            return np.eye(4)
        return read_kitti_calib(path)

    def poses(self, seq: Any) -> np.ndarray:
        """(F, 4, 4) velodyne poses ``T_world_velo`` of every frame of ``seq``."""
        seq = self.seq_name(seq)
        if seq not in self._poses:
            P = read_kitti_poses(self.poses_path(seq))
            self._poses[seq] = velodyne_poses(P, self.calib_Tr(seq))
        return self._poses[seq]

    def T(self, seq: Any, source_frame: int, target_frame: int) -> np.ndarray:
        """Ground truth mapping ``source_frame`` points into ``target_frame``'s frame."""
        P = self.poses(seq)
        for f in (source_frame, target_frame):
            if not 0 <= int(f) < len(P):
                raise InputError(f"frame {f} of sequence {seq} has no pose ({len(P)} poses)")
        return relative_transform(P[int(source_frame)], P[int(target_frame)])

    # ------------------------------------------------------------------ pairs
    def pair(
        self,
        seq: Any,
        source_frame: int,
        target_frame: int,
        T: np.ndarray | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> Pair:
        """A ``Pair`` for frames of ``seq``; ``T`` defaults to the pose-derived one."""
        seqn = self.seq_name(seq)
        T = self.T(seqn, source_frame, target_frame) if T is None else np.asarray(T, dtype=np.float64)
        md = {
            "id": f"{seqn}/{int(source_frame):06d}-{int(target_frame):06d}",
            "dataset": self.name,
            "sequence": seqn,
            "source_frame": int(source_frame),
            "target_frame": int(target_frame),
        }
        md.update(metadata or {})
        return Pair(
            PointsFile.of(self.scan_path(seqn, source_frame)),
            PointsFile.of(self.scan_path(seqn, target_frame)),
            T,
            md,
        )

    def pairs(self, triples: Iterable[Sequence[Any]], name: str = "pairs") -> PairList:
        """Pose-derived pairs from ``(seq, source_frame, target_frame)`` triples."""
        return PairList(name, [self.pair(s, a, b) for s, a, b in triples])


def nuscenes_layout(root: str | Path, poses_dir: str | Path | None = None) -> KittiOdometry:
    """The nuScenes export in KITTI layout: log-named sequences, LiDAR poses, no calib needed."""
    return KittiOdometry(root, poses_dir=poses_dir, calib="auto", name="nuscenes")


# --------------------------------------------------------------------------- list formats


def _pick_gt(odo: KittiOdometry, seq: Any, src: int, tgt: int, T_list: np.ndarray, gt: str) -> np.ndarray:
    if gt == "list":
        return T_list
    if gt == "poses":
        return odo.T(seq, src, tgt)
    raise InputError(f"gt must be 'list' or 'poses', got {gt!r}")


def umeregrobust_list_paths(path: str | Path, name: str | None = None) -> tuple[Path, Path]:
    """Resolve ``{name}_metadata.npy`` / ``{name}_gt_tforms.npy`` from a folder + name or either file."""
    p = Path(path)
    if name is None:
        for suffix in ("_metadata.npy", "_gt_tforms.npy"):
            if p.name.endswith(suffix):
                name = p.name[: -len(suffix)]
                p = p.parent
                break
        else:
            raise InputError(f"{p}: give the folder and the list name, or a *_metadata.npy file")
    meta, gt = p / f"{name}_metadata.npy", p / f"{name}_gt_tforms.npy"
    for f in (meta, gt):
        if not f.is_file():
            raise InputError(f"UMERegRobust list file {f} does not exist")
    return meta, gt


def load_umeregrobust_list(
    odo: KittiOdometry, path: str | Path, name: str | None = None, gt: str = "list"
) -> PairList:
    """UMERegRobust ``.npy`` problem list: metadata ``[seq, src, tgt]``, T maps src into tgt."""
    meta_path, gt_path = umeregrobust_list_paths(path, name)
    meta = np.load(meta_path, allow_pickle=False)
    tf = np.load(gt_path, allow_pickle=False).astype(np.float64)
    if meta.ndim != 2 or meta.shape[1] != 3 or tf.shape != (len(meta), 4, 4):
        raise InputError(f"{meta_path}: expected metadata (N, 3) and gt (N, 4, 4), got {meta.shape} and {tf.shape}")
    pairs = []
    for (seq, src, tgt), T in zip(meta.tolist(), tf):
        src, tgt = int(src), int(tgt)
        T = _pick_gt(odo, seq, src, tgt, T, gt)
        pairs.append(odo.pair(seq, src, tgt, T))
    lname = meta_path.name[: -len("_metadata.npy")]
    return PairList(f"{odo.name}:{lname}", pairs, {"format": "umeregrobust", "list": str(meta_path)})


def load_fcgf_pickle(odo: KittiOdometry, path: str | Path, gt: str = "list") -> PairList:
    """FCGF / GeoTransformer KITTI pickle: ``transform`` maps frame1 (source) into frame0 (target)."""
    path = Path(path)
    entries = read_pair_pickle(path)
    pairs = []
    for e in entries:
        try:
            seq, f0, f1, T = e["seq_id"], int(e["frame0"]), int(e["frame1"]), np.asarray(e["transform"], float)
        except (KeyError, TypeError) as exc:
            raise InputError(f"{path}: entries must hold seq_id, frame0, frame1, transform ({exc})") from None
        T = _pick_gt(odo, seq, f1, f0, T, gt)
        pairs.append(odo.pair(seq, f1, f0, T))
    return PairList(f"{odo.name}:{path.stem}", pairs, {"format": "fcgf_pickle", "list": str(path)})


def load_loop_closure_list(odo: KittiOdometry, path: str | Path, gt: str = "list") -> PairList:
    """KITTI loop-closure list: ``seq i seq_db j`` + 16 numbers; T maps frame i into frame j."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"pair list {path} does not exist")
    pairs = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#") or tok[0] == "seq":
            continue
        if len(tok) != 20:
            raise InputError(f"{path}:{ln}: expected 'seq i seq_db j' + 16 numbers, found {len(tok)} fields")
        seq, i, seq_db, j = tok[:4]
        if int(seq) != int(seq_db):
            raise InputError(f"{path}:{ln}: cross-sequence pairs ({seq} vs {seq_db}) are not supported")
        T = np.array(tok[4:], dtype=np.float64).reshape(4, 4)
        T = _pick_gt(odo, seq, int(i), int(j), T, gt)
        pairs.append(odo.pair(seq, int(i), int(j), T))
    return PairList(f"{odo.name}:{path.stem}", pairs, {"format": "loop_closure", "list": str(path)})


def is_loop_closure_list(path: str | Path) -> bool:
    """True when the text file looks like a KITTI loop-closure list."""
    try:
        with open(path) as fh:
            for line in fh:
                tok = line.split()
                if not tok or tok[0].startswith("#"):
                    continue
                if tok[0] == "seq":
                    return True
                return len(tok) == 20 and all(t.lstrip("-").isdigit() for t in tok[:4])
    except (OSError, UnicodeDecodeError):
        return False
    return False
