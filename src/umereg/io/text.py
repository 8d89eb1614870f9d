"""Text clouds ``.xyz`` / ``.txt`` / ``.csv``: >= 3 numeric columns, optional header
line(s) with column names."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from umereg.io._common import _TOKEN_SPLIT, _err, _group_attributes, _one_line

_MAX_HEADER_LINES = 100


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_text(path: Path):
    header_names: list[str] | None = None
    skip = 0
    delimiter: str | None = None
    lone_number_skipped = False
    with open(path, "r", encoding="utf-8-sig", errors="replace") as fh:
        for lineno, line in enumerate(fh):
            if lineno >= _MAX_HEADER_LINES:
                raise _err(path, f"no numeric data row in the first {_MAX_HEADER_LINES} lines")
            text = line.strip()
            if not text or text.startswith(("#", "//")):
                skip += 1
                continue
            tokens = [t for t in _TOKEN_SPLIT.split(text) if t]
            if all(_is_number(t) for t in tokens):
                if len(tokens) == 1 and not lone_number_skipped:
                    lone_number_skipped = True  # a point count before the data (.pts style)
                    skip += 1
                    continue
                delimiter = ";" if ";" in text else ("," if "," in text else None)
                break
            header_names = [t.strip("'\"") for t in tokens]  # column names
            skip += 1
        else:
            raise _err(path, "no numeric data rows (need lines of >= 3 numbers: x y z ...)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            table = np.loadtxt(
                path, dtype=np.float64, delimiter=delimiter, skiprows=skip,
                comments=("#", "//"), ndmin=2, encoding="utf-8-sig",
            )  # fmt: skip
        except ValueError as exc:
            msg = _one_line(exc).replace("ValueError: ", "").split("; use `usecols`")[0]
            raise _err(path, f"malformed text data after line {skip} ({msg})") from exc
    if table.shape[1] < 3:
        raise _err(
            path,
            f"has {table.shape[1]} column{'s' if table.shape[1] != 1 else ''}; "
            "need at least 3 (x y z)",
        )
    points = np.ascontiguousarray(table[:, :3])
    ncols = table.shape[1]
    if header_names is not None and len(header_names) == ncols:
        names = header_names
    else:
        names = [f"col{j}" for j in range(ncols)]
    columns = {}
    for j in range(3, ncols):
        name = names[j] if names[j] not in columns and names[j].lower() not in ("x", "y", "z") else f"col{j}"
        columns[name] = np.ascontiguousarray(table[:, j])
    return points, _group_attributes(columns)
