"""Pair lists for ``umereg batch``: which clouds to register, with optional initial
guesses and ground truth.

Accepted lists (``load_batch_pairs`` picks the reader by the file):

* **CSV / TSV table** (``.csv``, ``.tsv``) with a header. Required columns ``source`` and
  ``target`` (paths); optional ``id``, ``T_init`` (an initial guess, e.g. odometry) and
  ``T_gt`` (ground truth), each 16 (or 12: the top 3x4 rows) whitespace-separated numbers
  of ``T_target_source`` row-major in one cell; any other column is kept as metadata.
* **JSONL** (``.jsonl``), one object a line: ``source``, ``target``, optional ``id``,
  ``T_init``, ``T_target_source`` (ground truth; ``T_gt`` also accepted),
  ``source_transform`` (applied to the source when it is read) and ``metadata``.
  ``umereg make-benchmark`` writes this format.
* **KITTI pairs table** (the ``pairs.txt`` of ``../shared/data/kitti``):
  ``seq src tgt [columns] T(3x4)`` with the 12 numbers in columns 6-17; the scans are
  ``ROOT/sequences/<seq>/velodyne/<frame>.bin``.
* **Plain text** ``SOURCE TARGET`` a line (no ground truth), or ``SOURCE TARGET [extra
  columns] T_gt`` (16 or 12 numbers, as ``umereg.datasets.load_pair_list``).
* Every other list ``umereg bench`` reads (UMERegRobust ``.npy``, FCGF ``.pkl``, KITTI
  loop-closure lists, 3DMatch ``gt.log``) through ``umereg.datasets.open_pairs``.

Relative paths resolve against ``root`` (``--root``), else the list's folder. A cloud is
identified by its resolved path and optional source transform (``PointsFile``): every
pair naming the same file shares one prepared cloud.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from umereg.datasets.base import PointsFile
from umereg.errors import InputError


@dataclass
class BatchPair:
    """One pair of a batch: register ``source`` into ``target``."""

    index: int  # position in the list (rows are written in this order)
    id: str
    source: PointsFile
    target: PointsFile
    T_init: np.ndarray | None = None  # initial guess of T_target_source (odometry), optional
    T_gt: np.ndarray | None = None  # ground truth T_target_source, optional
    metadata: dict[str, Any] = field(default_factory=dict)


def _matrix(values: Any, where: str, what: str) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {what} is not a list of numbers") from None
    if a.size not in (12, 16):
        raise InputError(f"{where}: {what} must hold 16 numbers (4x4 row-major) or 12 (3x4), it holds {a.size}")
    T = np.eye(4)
    T[: a.size // 4] = a.reshape(-1, 4)
    if not np.all(np.isfinite(T)):
        raise InputError(f"{where}: {what} holds NaN or Inf")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(f"{where}: {what}'s last row must be 0 0 0 1")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InputError(f"{where}: {what} is not a rigid transform (its 3x3 block is not a rotation)")
    return T


def _resolve(p: str, base: Path) -> str:
    q = Path(str(p)).expanduser()
    return str(q if q.is_absolute() else base / q)


def _default_id(src: str, tgt: str) -> str:
    return f"{Path(src).stem}->{Path(tgt).stem}"


def _read_table(path: Path, base: Path, delimiter: str) -> list[BatchPair]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader((ln for ln in fh if not ln.lstrip().startswith("#")), delimiter=delimiter))
    if not rows:
        raise InputError(f"{path}: no pairs (a header with 'source' and 'target' columns, then one row a pair)")
    cols = set(rows[0].keys())
    if not {"source", "target"} <= cols:
        raise InputError(f"{path}: the header must name 'source' and 'target' columns, it has {sorted(cols)}")
    out = []
    for k, row in enumerate(rows):
        where = f"{path}:{k + 2}"
        src, tgt = (row.get("source") or "").strip(), (row.get("target") or "").strip()
        if not src or not tgt:
            raise InputError(f"{where}: empty source or target")
        T_init = _matrix(row["T_init"].split(), where, "T_init") if (row.get("T_init") or "").strip() else None
        T_gt = _matrix(row["T_gt"].split(), where, "T_gt") if (row.get("T_gt") or "").strip() else None
        md = {c: v for c, v in row.items() if c not in ("source", "target", "id", "T_init", "T_gt") and c}
        out.append(BatchPair(k, (row.get("id") or "").strip() or _default_id(src, tgt), PointsFile.of(_resolve(src, base)),
                             PointsFile.of(_resolve(tgt, base)), T_init, T_gt, md))
    return out


def _read_jsonl(path: Path, base: Path) -> list[BatchPair]:
    out = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path}:{ln}"
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{where}: not JSON ({exc})") from None
        if not isinstance(rec, dict) or "source" not in rec or "target" not in rec:
            raise InputError(f"{where}: a pair record needs 'source' and 'target'")
        src, tgt = str(rec["source"]), str(rec["target"])
        gt = rec.get("T_target_source", rec.get("T_gt"))
        st = rec.get("source_transform")
        out.append(BatchPair(
            len(out), str(rec.get("id") or _default_id(src, tgt)),
            PointsFile.of(_resolve(src, base), None if st is None else _matrix(st, where, "source_transform")),
            PointsFile.of(_resolve(tgt, base)),
            None if rec.get("T_init") is None else _matrix(rec["T_init"], where, "T_init"),
            None if gt is None else _matrix(gt, where, "T_target_source"),
            dict(rec.get("metadata") or {})))
    return out


def _is_kitti_table(path: Path) -> bool:
    for line in path.read_text().splitlines():
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        return len(tok) >= 17 and all(t.isdigit() for t in tok[:3])
    return False


def _read_kitti_table(path: Path, root: Path) -> list[BatchPair]:
    from umereg.datasets.kitti import KittiOdometry, read_pairs_table

    if not (root / "sequences").is_dir():
        raise InputError(f"{path} is a KITTI pairs table: give the dataset root holding sequences/ (--root), "
                         f"{root} has none")
    odo = KittiOdometry(root)
    out = []
    for seq, a, b, T in read_pairs_table(path):
        out.append(BatchPair(len(out), f"{seq}/{a}-{b}", PointsFile.of(odo.scan_path(seq, a)),
                             PointsFile.of(odo.scan_path(seq, b)), None, T,
                             {"sequence": seq, "source_frame": a, "target_frame": b}))
    return out


def _read_plain(path: Path, base: Path) -> list[BatchPair] | None:
    """``SOURCE TARGET`` lines (None when the file has lines with more fields)."""
    rows = []
    for line in path.read_text().splitlines():
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if len(tok) != 2:
            return None
        rows.append(tok)
    return [BatchPair(k, _default_id(s, t), PointsFile.of(_resolve(s, base)), PointsFile.of(_resolve(t, base)))
            for k, (s, t) in enumerate(rows)]


def load_batch_pairs(path: str | Path, root: str | Path | None = None) -> list[BatchPair]:
    """The pairs of a list file (see the module docstring), in list order, ids unique."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise InputError(f"pair list {path} does not exist")
    base = Path(root).expanduser() if root is not None else path.parent
    if root is not None and not base.is_dir():
        raise InputError(f"--root {base} is not a folder")
    name = path.name.lower()
    try:
        if name.endswith(".csv"):
            pairs = _read_table(path, base, ",")
        elif name.endswith(".tsv"):
            pairs = _read_table(path, base, "\t")
        elif name.endswith(".jsonl"):
            pairs = _read_jsonl(path, base)
        elif name.endswith(".txt") and _is_kitti_table(path):
            pairs = _read_kitti_table(path, base)
        else:
            pairs = _read_plain(path, base) if name.endswith(".txt") else None
            if pairs is None:
                pairs = _from_dataset_list(path, root)
    except UnicodeDecodeError:
        raise InputError(f"{path} is not a text pair list") from None
    if not pairs:
        raise InputError(f"{path} lists no pairs")
    seen: dict[str, int] = {}
    for k, p in enumerate(pairs):
        p.index = k
        if p.id in seen:
            seen[p.id] += 1
            p.id = f"{p.id}#{seen[p.id]}"
        else:
            seen[p.id] = 1
    return pairs


def _from_dataset_list(path: Path, root: str | Path | None) -> list[BatchPair]:
    from umereg.datasets import KittiOdometry, open_pairs

    odo = None
    if root is not None and (Path(root) / "sequences").is_dir():
        odo = KittiOdometry(root)
    pl = open_pairs(path, base=root, odometry=odo)
    out = []
    for p in pl:
        clouds = []
        for c, role in ((p.source, "source"), (p.target, "target")):
            if not isinstance(c, PointsFile):
                raise InputError(f"{path}: pair {p.id}'s {role} is not a file; batch registers files")
            clouds.append(c)
        md = {k: v for k, v in p.metadata.items() if k not in ("id", "index")}
        out.append(BatchPair(len(out), p.id, clouds[0], clouds[1], None, np.asarray(p.T_target_source), md))
    return out


def cloud_key(cloud: PointsFile) -> str:
    """A stable text key of one cloud (its path, and its transform when it has one)."""
    if cloud.transform is None:
        return cloud.path
    digits = ",".join(f"{v:.12g}" for row in cloud.transform for v in row)
    return f"{cloud.path}@[{digits}]"
