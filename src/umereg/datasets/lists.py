"""Dataset-agnostic pair lists: the generic text format and umereg's JSONL.

Generic text (``.txt``), one pair a line, ``#`` comments::

    SOURCE_PATH TARGET_PATH [extra columns ...] T00 T01 ... T33

The last 16 numbers are ``T_target_source`` row-major (12 numbers = its top 3x4 rows
also work); columns between the paths and the matrix are kept in
``metadata["columns"]``. Relative paths are resolved against ``base`` (the ``--root``
folder), or the list file's folder when no base is given.

JSONL (``.jsonl``, what ``umereg make-benchmark`` writes), one object a line::

    {"id": "00/000001-000000", "source": "sequences/00/velodyne/000001.bin",
     "target": "...", "T_target_source": [[...4 rows...]],
     "source_transform": [[...]] (optional), "metadata": {...}}

``source_transform`` (4x4) is applied to the source scan when it is loaded: augmented
pairs (an extra rotation of the source) store it, and their ``T_target_source`` already
includes its inverse.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from umereg.datasets.base import Pair, PairList, PointsFile
from umereg.errors import InputError


def _resolve(p: str, base: Path) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() else base / q


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def load_pair_list(path: str | Path, base: str | Path | None = None, name: str | None = None) -> PairList:
    """Generic pair list (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"pair list {path} does not exist")
    base = Path(base) if base is not None else path.parent
    pairs = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        nums = 0
        while nums < len(tok) - 2 and _is_number(tok[-1 - nums]):
            nums += 1
        if nums >= 16:
            k = 16
        elif nums >= 12:
            k = 12
        else:
            raise InputError(
                f"{path}:{ln}: expected 'source target' + 16 numbers (T_target_source row-major), "
                f"found {len(tok)} fields"
            )
        vals = np.array(tok[-k:], dtype=np.float64)
        T = np.eye(4)
        T[: k // 4] = vals.reshape(-1, 4)
        if k == 16 and not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
            raise InputError(f"{path}:{ln}: the matrix's last row must be 0 0 0 1")
        src, tgt = tok[0], tok[1]
        extra = tok[2:-k]
        md: dict[str, Any] = {"id": f"{Path(src).stem}->{Path(tgt).stem}", "source_path": src, "target_path": tgt}
        if extra:
            md["columns"] = extra
        pairs.append(Pair(PointsFile.of(_resolve(src, base)), PointsFile.of(_resolve(tgt, base)), T, md))
    return PairList(name or path.stem, pairs, {"format": "pair_list", "list": str(path)})


def write_pair_list(path: str | Path, rows: Iterable[tuple[str, str, np.ndarray]], header: str | None = None) -> None:
    """Write ``(source, target, T_target_source)`` rows in the generic text format."""
    lines = [f"# {header}"] if header else []
    lines.append("# source target T_target_source (16 numbers, row-major; maps source points into the target frame)")
    for src, tgt, T in rows:
        nums = " ".join(f"{v:.9g}" for v in np.asarray(T, dtype=np.float64).reshape(-1))
        lines.append(f"{src} {tgt} {nums}")
    Path(path).write_text("\n".join(lines) + "\n")


def load_jsonl(path: str | Path, base: str | Path | None = None, name: str | None = None) -> PairList:
    """umereg's JSONL pair list (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"pair list {path} does not exist")
    base = Path(base) if base is not None else path.parent
    pairs = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            T = np.asarray(rec["T_target_source"], dtype=np.float64).reshape(4, 4)
            src, tgt = rec["source"], rec["target"]
        except (json.JSONDecodeError, KeyError, ValueError, TypeError) as exc:
            raise InputError(f"{path}:{ln}: not a pair record ({exc})") from None
        st = rec.get("source_transform")
        md = dict(rec.get("metadata") or {})
        md["id"] = rec.get("id", md.get("id", f"{ln - 1:06d}"))
        pairs.append(
            Pair(
                PointsFile.of(_resolve(src, base), None if st is None else np.asarray(st, dtype=np.float64)),
                PointsFile.of(_resolve(tgt, base)),
                T,
                md,
            )
        )
    return PairList(name or path.stem, pairs, {"format": "jsonl", "list": str(path)})


def pair_record(
    pair_id: str,
    source: str,
    target: str,
    T_target_source: np.ndarray,
    metadata: dict[str, Any] | None = None,
    source_transform: np.ndarray | None = None,
) -> dict[str, Any]:
    """One JSONL record (floats rounded to 9 significant digits for stable files)."""

    def mat(M: np.ndarray) -> list[list[float]]:
        return [[float(f"{v:.9g}") for v in row] for row in np.asarray(M, dtype=np.float64)]

    rec: dict[str, Any] = {"id": pair_id, "source": source, "target": target, "T_target_source": mat(T_target_source)}
    if source_transform is not None:
        rec["source_transform"] = mat(source_transform)
    rec["metadata"] = metadata or {}
    return rec


def write_jsonl(path: str | Path, records: Iterable[dict[str, Any]]) -> None:
    with open(path, "w") as fh:
        for rec in records:
            fh.write(json.dumps(rec, sort_keys=False) + "\n")
