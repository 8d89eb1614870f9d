"""Stanford ``.ply``: the reader (vertex element; a fast path for simple ASCII files,
plyfile otherwise) and :func:`write_ply`. plyfile is imported lazily."""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np

from umereg.errors import InputError
from umereg.io._common import _as_path, _err, _native, _one_line, _split_columns


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _ply_ascii_fast(path: Path):
    """Read the vertex element of an ASCII PLY with one vectorised parse, when the
    header is simple (vertex first, scalar properties only). Returns None when the
    file needs the general reader (plyfile)."""
    with open(path, "rb") as fh:
        magic = fh.readline().strip()
        if magic != b"ply":
            raise _err(path, "not a PLY file (first line is not 'ply')")
        fmt = None
        elements: list[tuple[str, int, list[tuple[str, str]]]] = []
        for _ in range(10000):
            raw = fh.readline()
            if not raw:
                return None  # no end_header: let plyfile report it
            words = raw.decode("ascii", errors="replace").split()
            if not words:
                continue
            key = words[0]
            if key == "end_header":
                break
            if key == "format" and len(words) >= 2:
                fmt = words[1]
            elif key == "element" and len(words) >= 3:
                try:
                    elements.append((words[1], int(words[2]), []))
                except ValueError:
                    return None
            elif key == "property" and elements:
                if len(words) == 3 and words[1] in _PLY_TYPES:
                    elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
                else:
                    elements[-1][2].append(("", ""))  # list or unknown property
        else:
            return None
        if fmt != "ascii" or not elements or elements[0][0] != "vertex":
            return None
        _, count, props = elements[0]
        if not props or any(not name for name, _ in props):
            return None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                table = np.loadtxt(fh, dtype=np.float64, max_rows=count, ndmin=2)
            except ValueError as exc:
                raise _err(path, f"malformed ASCII PLY vertex data ({_one_line(exc)})") from exc
    if count == 0:
        table = np.empty((0, len(props)))
    if table.shape != (count, len(props)):
        raise _err(
            path,
            f"truncated or malformed ASCII PLY: header declares {count} vertices with "
            f"{len(props)} properties, data has {table.shape[0]} rows of {table.shape[1]}",
        )
    columns: dict[str, np.ndarray] = {}
    for j, (name, dtype) in enumerate(props):
        col = table[:, j]
        # Coordinates keep every digit written in the text; extras get their declared type.
        columns[name] = col.copy() if name.lower() in ("x", "y", "z") else col.astype(dtype)
    return columns


_PLY_MAX_HEADER = 1 << 20


def _check_ply_sizes(path: Path, size: int) -> None:
    """Check every element count of a PLY header against the bytes that follow it, so
    that an absurd count (``element vertex 1000000000000``) is a clear error instead of
    an allocation: each row needs at least its scalar bytes plus one length per list
    (binary), or one character and a separator per property (ASCII)."""
    import plyfile

    with open(path, "rb") as fh:
        if fh.readline(8).rstrip(b"\r\n") != b"ply":
            raise _err(path, "not a PLY file (first line is not 'ply')")
        fh.seek(0)
        if b"end_header" not in fh.read(_PLY_MAX_HEADER):
            raise _err(path, f"corrupt or truncated PLY header (no 'end_header' in the first {_PLY_MAX_HEADER} bytes)")
        fh.seek(0)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                header = plyfile.PlyData._parse_header(fh)
        except (plyfile.PlyParseError, ValueError, KeyError, IndexError, UnicodeDecodeError) as exc:
            raise _err(path, f"corrupt PLY header ({_one_line(exc)})") from exc
        avail = size - fh.tell()
    need = 0
    for element in header.elements:
        props = element.properties
        if header.text:
            row = 2 * len(props)
        else:
            row = 0
            for prop in props:
                if isinstance(prop, plyfile.PlyListProperty):
                    row += np.dtype(prop.list_dtype()[0]).itemsize
                else:
                    row += np.dtype(prop.dtype()).itemsize
        need += element.count * row
        if need > avail + 1:
            raise _err(
                path,
                f"corrupt or truncated PLY: header declares {element.count} '{element.name}' elements "
                f"(at least {need} bytes of data), {avail} bytes follow the header",
            )


def _read_ply(path: Path):
    import plyfile

    _check_ply_sizes(path, path.stat().st_size)
    columns = _ply_ascii_fast(path)
    if columns is None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ply = plyfile.PlyData.read(str(path), mmap=False)
        except plyfile.PlyParseError as exc:
            raise _err(path, f"corrupt or truncated PLY ({_one_line(exc)})") from exc
        except (ValueError, EOFError, IndexError, KeyError, UnicodeDecodeError) as exc:
            raise _err(path, f"corrupt or truncated PLY ({_one_line(exc)})") from exc
        names = [el.name for el in ply.elements]
        if "vertex" not in names:
            raise _err(path, f"PLY has no 'vertex' element (elements: {', '.join(names) or 'none'})")
        vertex = ply["vertex"]
        columns = {}
        for prop in vertex.properties:
            if isinstance(prop, plyfile.PlyListProperty):
                continue  # per-vertex lists are not point attributes
            columns[prop.name] = _native(vertex.data[prop.name])
    return _split_columns(path, columns, "PLY vertex element")


# ------------------------------------------------------------------------ writers


def _ply_dtype(arr: np.ndarray, name: str) -> np.dtype:
    kind, size = arr.dtype.kind, arr.dtype.itemsize
    if kind == "b":
        return np.dtype("u1")
    if kind == "f":
        return np.dtype("f8") if size >= 8 else np.dtype("f4")
    if kind in "iu":
        if size <= 4:
            return arr.dtype.newbyteorder("=")
        lo, hi = (int(arr.min()), int(arr.max())) if arr.size else (0, 0)
        if kind == "u" and hi <= np.iinfo(np.uint32).max:
            return np.dtype("u4")
        if kind == "i" and np.iinfo(np.int32).min <= lo and hi <= np.iinfo(np.int32).max:
            return np.dtype("i4")
        return np.dtype("f8")
    raise InputError(f"attribute {name!r} has dtype {arr.dtype}, which PLY cannot store")


def write_ply(
    path: str | os.PathLike,
    points: np.ndarray,
    attributes: dict[str, np.ndarray] | None = None,
    binary: bool = True,
) -> None:
    """Write a point cloud as PLY (binary little-endian by default, ASCII if not).

    float32 points are written as ``float``; any other numeric dtype as ``double`` so
    float64 coordinates round-trip exactly. Attributes: ``"normals"`` (N,3) becomes
    nx/ny/nz, ``"rgb"`` (N,3) red/green/blue (uchar when the values fit, else their own
    type), other (N,) arrays a property of that name, (N, k) arrays name_0..name_{k-1}.
    """
    import plyfile

    p = _as_path(path)
    pts = np.asarray(points)
    if pts.dtype.kind not in "biuf" or pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{p}: points must be a numeric (N, 3) array, got {pts.dtype} {pts.shape}")
    n = pts.shape[0]
    coord_t = np.dtype("f4") if pts.dtype == np.float32 else np.dtype("f8")
    fields: list[tuple[str, np.ndarray, np.dtype]] = [
        (c, pts[:, j], coord_t) for j, c in enumerate("xyz")
    ]
    for key, value in (attributes or {}).items():
        arr = np.asarray(value)
        if arr.ndim == 0 or arr.shape[0] != n:
            raise InputError(f"{p}: attribute {key!r} has shape {arr.shape}, expected ({n}, ...)")
        if arr.ndim > 2:
            raise InputError(f"{p}: attribute {key!r} has {arr.ndim} dimensions, at most 2 allowed")
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_\-]*", str(key)):
            raise InputError(f"{p}: attribute name {key!r} is not a valid PLY property name")
        if key == "normals" and arr.ndim == 2 and arr.shape[1] == 3:
            names = ["nx", "ny", "nz"]
        elif key == "rgb" and arr.ndim == 2 and arr.shape[1] in (3, 4):
            names = ["red", "green", "blue", "alpha"][: arr.shape[1]]
            if arr.dtype.kind in "iub" and arr.size and 0 <= arr.min() and arr.max() <= 255:
                arr = arr.astype(np.uint8)
        elif arr.ndim == 2:
            names = [f"{key}_{k}" for k in range(arr.shape[1])]
        else:
            names = [str(key)]
        cols = [arr] if arr.ndim == 1 else [arr[:, k] for k in range(arr.shape[1])]
        for name, col in zip(names, cols):
            fields.append((name, col, _ply_dtype(col, str(key))))
    seen: set[str] = set()
    for name, _, _ in fields:
        if name in seen:
            raise InputError(f"{p}: PLY property {name!r} would be written twice")
        seen.add(name)
    table = np.empty(n, dtype=[(name, dt) for name, _, dt in fields])
    for name, col, _ in fields:
        table[name] = col
    element = plyfile.PlyElement.describe(table, "vertex")
    try:
        plyfile.PlyData([element], text=not binary, byte_order="<").write(str(p))
    except OSError as exc:
        raise InputError(f"{p}: cannot write file ({exc.strerror or _one_line(exc)})") from exc
