"""Rigid transforms: :func:`read_transform` and :func:`write_transform` (``.json``,
``.txt`` with 12 or 16 numbers, ``.npy``)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from umereg.errors import InputError
from umereg.io._common import _TOKEN_SPLIT, _as_path, _err, _one_line


def _check_transform(T: Any, where: str) -> np.ndarray:
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: transform is not numeric ({_one_line(exc)})") from exc
    if M.shape == (3, 4):
        M = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
    if M.shape != (4, 4):
        raise InputError(f"{where}: transform must be 4x4 (or 3x4), got shape {M.shape}")
    if not np.isfinite(M).all():
        raise InputError(f"{where}: transform contains NaN/Inf")
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InputError(f"{where}: last row of the 4x4 transform must be 0 0 0 1, got {M[3].tolist()}")
    R = M[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-2 or np.linalg.det(R) <= 0:
        raise InputError(f"{where}: the 3x3 block is not a rotation (not orthonormal or det <= 0)")
    return M


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def write_transform(path: str | os.PathLike, T: np.ndarray, **metadata: Any) -> None:
    """Write a rigid transform (target <- source), format by extension.

    ``.json``: ``{"T_target_source": 4x4 list, **metadata}``; ``.txt``: one line of 12
    numbers (row-major 3x4, KITTI style; metadata is not stored); ``.npy``: the 4x4 array.
    Numbers are written with full float64 precision.
    """
    p = _as_path(path)
    M = _check_transform(T, str(p))
    suffix = p.suffix.lower()
    try:
        if suffix == ".json":
            if "T_target_source" in metadata:
                raise InputError(f"{p}: metadata key 'T_target_source' is reserved")
            try:
                text = json.dumps({"T_target_source": M.tolist(), **metadata}, indent=2,
                                  default=_json_default)  # fmt: skip
            except (TypeError, ValueError) as exc:
                raise InputError(f"{p}: metadata is not JSON serialisable ({_one_line(exc)})") from exc
            p.write_text(text + "\n", encoding="utf-8")
        elif suffix == ".txt":
            p.write_text(" ".join(repr(float(v)) for v in M[:3].ravel()) + "\n", encoding="utf-8")
        elif suffix == ".npy":
            np.save(p, M)
        else:
            raise InputError(f"{p}: unknown transform file extension {suffix or '(none)'!r}; use .json, .txt or .npy")
    except OSError as exc:
        raise InputError(f"{p}: cannot write file ({exc.strerror or _one_line(exc)})") from exc


def _numbers_from_text(p: Path, text: str) -> list[float]:
    values: list[float] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        for token in _TOKEN_SPLIT.split(line):
            if not token:
                continue
            try:
                values.append(float(token))
            except ValueError:
                raise InputError(f"{p}: line {lineno}: {token!r} is not a number") from None
    return values


def read_transform(path: str | os.PathLike) -> np.ndarray:
    """Read a 4x4 rigid transform (float64).

    Accepts the ``.json`` of :func:`write_transform` (key ``T_target_source``, or a bare
    4x4 / 3x4 list), ``.npy`` (4,4) or (3,4), and any other suffix as text holding 12
    (3x4 row-major) or 16 (4x4 row-major) numbers; ``#`` comments are ignored.
    """
    p = _as_path(path)
    if not p.exists():
        raise _err(p, "file not found")
    if p.is_dir():
        raise _err(p, "is a directory, not a transform file")
    suffix = p.suffix.lower()
    try:
        if suffix == ".npy":
            try:
                raw: Any = np.load(p, allow_pickle=False)
            except (ValueError, EOFError) as exc:
                raise _err(p, f"not a valid .npy file ({_one_line(exc)})") from exc
        elif suffix == ".json":
            try:
                doc = json.loads(p.read_text(encoding="utf-8"))
            except (ValueError, UnicodeDecodeError) as exc:
                raise _err(p, f"not valid JSON ({_one_line(exc)})") from exc
            if isinstance(doc, dict):
                key = next((k for k in ("T_target_source", "T", "transform") if k in doc), None)
                if key is None:
                    raise _err(p, "JSON has no 'T_target_source' key")
                raw = doc[key]
            else:
                raw = doc
        else:
            try:
                text = p.read_text(encoding="utf-8")
            except UnicodeDecodeError as exc:
                raise _err(p, "not a text file of 12 or 16 numbers") from exc
            values = _numbers_from_text(p, text)
            if len(values) == 12:
                raw = np.array(values).reshape(3, 4)
            elif len(values) == 16:
                raw = np.array(values).reshape(4, 4)
            else:
                raise _err(
                    p,
                    f"holds {len(values)} numbers; a transform needs 12 (3x4) or 16 (4x4)",
                )
    except OSError as exc:
        raise _err(p, f"cannot read file ({exc.strerror or _one_line(exc)})") from exc
    return _check_transform(raw, str(p))
