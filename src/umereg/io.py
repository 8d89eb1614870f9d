"""Point-cloud and rigid-transform I/O.

Reading dispatches on the file suffix (case-insensitive, ``.pcd.bin`` is recognised
before ``.bin``)::

    cloud = read_cloud("scan.pcd")      # PointCloudData(points (N,3) float64, attributes, path)
    xyz = read_points("000000.bin")     # just the (N,3) float64 coordinates

Coordinates are returned exactly as stored, converted to float64 (no centring, no
filtering: NaN rows are kept; :func:`umereg.inputs.as_points` drops them). Per-point
extras land in ``attributes`` under normalised names: ``"normals"`` (N,3), ``"rgb"``
(N,3), ``"intensity"``, ``"ring"``, ... (see ``docs/io.md``).

Every failure a user can cause (missing file, unknown suffix, corrupt or truncated
file, wrong shape) raises :class:`umereg.errors.InputError` with a one-line message
that names the file and says what is wrong.
"""

from __future__ import annotations

import json
import os
import re
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from umereg.errors import InputError

__all__ = [
    "SUPPORTED_FORMATS",
    "PointCloudData",
    "detect_format",
    "read_cloud",
    "read_points",
    "read_transform",
    "write_ply",
    "write_transform",
]

SUPPORTED_FORMATS: dict[str, str] = {
    ".bin": "KITTI Velodyne scan: raw float32 N x 4 (x y z intensity)",
    ".pcd.bin": "nuScenes lidar sweep: raw float32 N x 5 (x y z intensity ring)",
    ".pcd": "PCL point cloud (ascii, binary, binary_compressed)",
    ".ply": "Stanford PLY (ascii, binary little/big endian), vertex element",
    ".npy": "NumPy array N x >=3 (x y z first), or structured array with x/y/z fields",
    ".npz": "NumPy archive: array 'points' or 'xyz', or its only array",
    ".xyz": "text, whitespace/comma separated, >=3 columns (x y z ...)",
    ".txt": "text, whitespace/comma separated, >=3 columns (x y z ...)",
    ".csv": "text, comma separated, >=3 columns, optional header line",
    ".las": "ASPRS LAS (needs laspy: pip install 'umereg[las]')",
    ".laz": "compressed LAS (needs laspy + lazrs: pip install 'umereg[las]')",
}

_LAS_HINT = "pip install 'umereg[las]'"
_MAX_MSG = 240  # longest quoted library message kept in an error


# --------------------------------------------------------------------------- data


@dataclass
class PointCloudData:
    """A point cloud as read from a file.

    ``points`` is (N, 3) float64 in the file's own units and frame (metres for every
    supported sensor format), exactly as stored. ``attributes`` holds per-point extras,
    each with first dimension N (e.g. ``"intensity"`` (N,), ``"normals"`` (N, 3)).
    """

    points: np.ndarray
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    path: Path | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must be an (N, 3) array, got shape {pts.shape}")
        self.points = np.ascontiguousarray(pts, dtype=np.float64)
        n = self.points.shape[0]
        attrs: dict[str, np.ndarray] = {}
        for key, value in dict(self.attributes).items():
            arr = np.asarray(value)
            if arr.ndim == 0 or arr.shape[0] != n:
                raise InputError(
                    f"attribute {key!r} has shape {arr.shape}, expected first dimension {n}"
                )
            attrs[str(key)] = arr
        self.attributes = attrs
        if self.path is not None and not isinstance(self.path, Path):
            self.path = Path(self.path)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def select(self, index: Any) -> PointCloudData:
        """A new cloud with the rows picked by ``index`` (boolean mask or indices),
        applied to ``points`` and every attribute alike."""
        idx = np.asarray(index)
        return PointCloudData(
            self.points[idx],
            {k: v[idx] for k, v in self.attributes.items()},
            self.path,
        )


# ------------------------------------------------------------------------ helpers


def _err(path: Path | str, message: str) -> InputError:
    return InputError(f"{path}: {message}")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if len(text) > _MAX_MSG:
        text = text[: _MAX_MSG - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _as_path(path: Any, what: str = "path") -> Path:
    if isinstance(path, Path):
        return path
    if isinstance(path, (str, os.PathLike)):
        return Path(os.fspath(path))
    raise InputError(f"{what} must be a str or os.PathLike, got {type(path).__name__}")


def detect_format(path: str | os.PathLike) -> str:
    """The :data:`SUPPORTED_FORMATS` key for ``path`` from its suffix (case-insensitive).

    Raises :class:`InputError` for an unknown suffix and for Open3D feature files
    (``*.fpfh.bin``), which are not point clouds."""
    p = _as_path(path)
    name = p.name.lower()
    if name.endswith(".fpfh.bin"):
        raise _err(
            p,
            "is an Open3D FPFH feature file (.fpfh.bin: int32 dim, int32 n, float64 n x dim), "
            "not a point cloud",
        )
    if name.endswith(".pcd.bin"):
        return ".pcd.bin"
    suffix = p.suffix.lower()
    if suffix in SUPPORTED_FORMATS:
        return suffix
    shown = suffix or "(none)"
    raise _err(
        p,
        f"unknown point-cloud file extension {shown!r}; supported: "
        + ", ".join(SUPPORTED_FORMATS),
    )


# Per-point columns whose names are merged into one (N, k) attribute.
_GROUPS: dict[str, tuple[tuple[str, ...], ...]] = {
    "normals": (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z")),
    "rgb": (
        ("red", "green", "blue"),
        ("r", "g", "b"),
        ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ),
}


def _native(arr: np.ndarray) -> np.ndarray:
    """A contiguous, owned, native-byte-order copy of ``arr``."""
    arr = np.asarray(arr)
    if arr.dtype.byteorder not in ("=", "|"):
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return np.array(arr, copy=True, order="C")


def _split_columns(
    path: Path, columns: dict[str, np.ndarray], kind: str
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Split named per-point columns into (N,3) float64 xyz and normalised attributes."""
    lower = {name.lower(): name for name in columns}
    missing = [c for c in ("x", "y", "z") if c not in lower]
    if missing:
        raise _err(
            path,
            f"{kind} has no {'/'.join(missing)} field(s) (fields: {', '.join(columns) or 'none'})",
        )
    xyz_names = [lower[c] for c in ("x", "y", "z")]
    points = np.empty((len(columns[xyz_names[0]]), 3), dtype=np.float64)
    for j, name in enumerate(xyz_names):
        points[:, j] = columns[name]
    rest = {k: v for k, v in columns.items() if k not in xyz_names}
    return points, _group_attributes(rest)


def _group_attributes(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    used: set[str] = set()
    lower = {name.lower(): name for name in columns}
    for target, variants in _GROUPS.items():
        if target in lower:  # already provided as one column block
            continue
        for names in variants:
            if all(n in lower for n in names):
                parts = [columns[lower[n]] for n in names]
                if all(p.ndim == 1 for p in parts):
                    dtype = np.result_type(*parts)
                    out[target] = np.stack(parts, axis=1).astype(dtype, copy=False)
                    used.update(lower[n] for n in names)
                    break
    for name, value in columns.items():
        if name not in used:
            out[name] = value
    return out


def _check_plausible_float_scan(path: Path, points: np.ndarray, layout: str) -> None:
    """Reject raw float files that decode to garbage: no real scan has coordinates
    beyond 1e8 m, while random bytes read as float32 put most rows out there."""
    if points.shape[0] == 0:
        return
    with np.errstate(invalid="ignore"):
        huge = np.abs(points) > 1e8
    bad = int(np.count_nonzero(huge.any(axis=1)))
    if bad > max(10, 0.01 * points.shape[0]):
        raise _err(
            path,
            f"does not look like a {layout} scan: {bad} of {points.shape[0]} points have "
            "coordinates beyond 1e8 m (wrong format or corrupt file)",
        )


def _check_feature_file(path: Path, size: int) -> None:
    """Open3D feature dumps (int32 dim, int32 n, then n x dim floats) are not clouds."""
    if size < 8:
        return
    with open(path, "rb") as fh:
        head = np.frombuffer(fh.read(8), dtype="<i4")
    dim, n = int(head[0]), int(head[1])
    if 0 < dim <= 4096 and n >= 0 and size - 8 in (dim * n * 8, dim * n * 4):
        raise _err(
            path,
            f"is a feature file (int32 dim={dim}, int32 n={n}, then {n} x {dim} floats, "
            "e.g. Open3D FPFH), not a point cloud",
        )


# ------------------------------------------------------------------------ readers


def _read_raw_float(path: Path, ncols: int, names: tuple[str, ...], layout: str):
    size = path.stat().st_size
    _check_feature_file(path, size)
    row = 4 * ncols
    if size % row:
        raise _err(
            path,
            f"{layout} file must hold float32 N x {ncols} ({row} bytes per point), but its "
            f"size {size} bytes is not a multiple of {row}: truncated or not a {layout} file",
        )
    data = np.fromfile(path, dtype="<f4").reshape(-1, ncols)
    with np.errstate(invalid="ignore"):  # signalling NaNs in a corrupt file
        points = data[:, :3].astype(np.float64)
    _check_plausible_float_scan(path, points, layout)
    attrs = {name: np.ascontiguousarray(data[:, 3 + i]) for i, name in enumerate(names)}
    return points, attrs


def _read_kitti_bin(path: Path):
    return _read_raw_float(path, 4, ("intensity",), "KITTI .bin")


def _read_nuscenes_bin(path: Path):
    return _read_raw_float(path, 5, ("intensity", "ring"), "nuScenes .pcd.bin")


def _pcd_header_problem(exc: BaseException) -> str:
    try:  # pydantic.ValidationError: name the header keys that are missing / invalid
        errors = exc.errors()  # type: ignore[attr-defined]
        keys = sorted({str(e["loc"][0]).upper() for e in errors if e.get("loc")})
        if keys:
            return "invalid PCD header: missing or invalid " + ", ".join(keys)
    except Exception:
        pass
    return f"invalid PCD header ({_one_line(exc)})"


_PCD_TYPES = {("F", 4), ("F", 8), ("U", 1), ("U", 2), ("U", 4), ("U", 8), ("I", 1), ("I", 2), ("I", 4), ("I", 8)}
_PCD_MAX_VALUES = 10_000  # values per point (sum of COUNT); PCL's largest descriptors hold a few hundred
_PCD_MAX_HEADER_LINE = 1 << 20
_LZF_MAX_RATIO = 100  # LZF expands at most ~88x (a 3-byte back-reference copies <= 264 bytes)


def _check_pcd_header(path: Path, size: int) -> None:
    """Validate a PCD header before pypcd4 reads the data, so that a corrupt header
    (absurd POINTS or COUNT, lost DATA line, lying binary_compressed sizes) is a clear
    error instead of a giant allocation: every size is checked against the file size.

    Reads the header exactly as pypcd4 does (the first 10 non-comment lines, up to DATA)."""
    from pypcd4.pypcd4 import MetaData

    lines: list[str] = []
    with open(path, "rb") as fh:
        while True:
            raw = fh.readline(_PCD_MAX_HEADER_LINE)
            if not raw:
                break
            if len(raw) >= _PCD_MAX_HEADER_LINE and not raw.endswith(b"\n"):
                raise _err(path, f"not a PCD file (header line longer than {_PCD_MAX_HEADER_LINE} bytes)")
            try:
                line = raw.decode("utf-8").strip()
            except UnicodeDecodeError as exc:
                raise _err(path, "not a PCD file (header is not text)") from exc
            if line.startswith("#") or not line:
                continue
            lines.append(line)
            if line.startswith("DATA") or len(lines) >= 10:
                break
        data_offset = fh.tell()
    try:
        md = MetaData.parse_header(lines)
    except Exception as exc:
        if type(exc).__name__ == "ValidationError":
            raise _err(path, _pcd_header_problem(exc)) from exc
        raise _err(path, f"invalid PCD header ({_one_line(exc)})") from exc
    if not lines or not lines[-1].startswith("DATA"):  # pypcd4 would assume binary_compressed
        raise _err(path, "invalid PCD header: no DATA line in the first 10 header lines "
                         "(VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS DATA)")  # fmt: skip
    lengths = {"FIELDS": len(md.fields), "SIZE": len(md.size), "TYPE": len(md.type), "COUNT": len(md.count)}
    if len(set(lengths.values())) != 1:
        raise _err(path, "invalid PCD header: " + ", ".join(f"{k} has {v}" for k, v in lengths.items())
                   + " entries (one per field needed)")  # fmt: skip
    bad = [f"{t}{s}" for t, s in zip(md.type, md.size) if (t, s) not in _PCD_TYPES]
    if bad:
        raise _err(path, f"invalid PCD header: unsupported TYPE/SIZE {', '.join(bad)} (F4 F8 U1-8 I1-8)")
    n_values = sum(md.count)
    if n_values > _PCD_MAX_VALUES:
        raise _err(path, f"invalid PCD header: COUNT sums to {n_values} values per point (at most {_PCD_MAX_VALUES})")
    row = sum(s * c for s, c in zip(md.size, md.count))
    n = int(md.points)
    if n == 0:
        return
    avail = size - data_offset
    encoding = str(getattr(md.data, "value", md.data))
    if encoding == "ascii":
        if n > avail // (2 * n_values) + 1:  # each value needs a digit and a separator
            raise _err(path, f"truncated PCD (ascii): header says POINTS {n}, but only {avail} bytes of data follow")
        return
    if encoding == "binary":
        if n * row > avail:
            if avail % row:
                raise _err(path, f"corrupt or truncated PCD data (binary): header says POINTS {n} of {row} bytes, "
                                 f"but {avail} bytes follow the header")  # fmt: skip
            raise _err(path, f"truncated PCD (binary): header says POINTS {n}, data holds {avail // row}")
        return
    # binary_compressed: uint32 compressed size, uint32 uncompressed size, LZF data
    if avail < 8:
        raise _err(path, f"truncated PCD ({encoding}): {avail} bytes after the header, no compressed block")
    with open(path, "rb") as fh:
        fh.seek(data_offset)
        comp, raw_size = struct.unpack("<II", fh.read(8))
    if comp > avail - 8:
        raise _err(path, f"truncated PCD ({encoding}): compressed block of {comp} bytes, "
                         f"{avail - 8} bytes in the file")  # fmt: skip
    if n * row > _LZF_MAX_RATIO * comp + 1024 or raw_size > _LZF_MAX_RATIO * comp + 1024:
        raise _err(path, f"corrupt PCD ({encoding}): POINTS {n} x {row} bytes (uncompressed size {raw_size}) "
                         f"cannot come from {comp} compressed bytes")  # fmt: skip
    if raw_size != n * row:
        raise _err(path, f"corrupt PCD ({encoding}): uncompressed size {raw_size} bytes, but POINTS {n} x {row} "
                         f"bytes per point = {n * row}")  # fmt: skip


def _read_pcd(path: Path):
    from pypcd4 import PointCloud

    with open(path, "rb") as fh:
        first = fh.read(512)
    if b"\x00" in first.split(b"DATA", 1)[0]:
        raise _err(path, "not a PCD file (binary bytes in the header)")
    _check_pcd_header(path, path.stat().st_size)
    try:
        with open(path, "rb") as fh:
            pc = PointCloud.from_fileobj(fh)
    except UnicodeDecodeError as exc:
        raise _err(path, "not a PCD file (header is not text)") from exc
    except (InputError, MemoryError):
        raise
    except Exception as exc:
        if type(exc).__name__ == "ValidationError":
            raise _err(path, _pcd_header_problem(exc)) from exc
        msg = _one_line(exc).split("; use `usecols`")[0]
        if b"DATA ascii" in first:
            raise _err(
                path,
                f"malformed or truncated ASCII PCD data ({msg}); values must be separated "
                "by single spaces",
            ) from exc
        raise _err(path, f"corrupt or truncated PCD data ({msg})") from exc

    md = pc.metadata
    data = pc.pc_data
    encoding = str(getattr(md.data, "value", md.data))
    if len(data) != md.points:
        what = "truncated" if len(data) < md.points else "inconsistent"
        raise _err(
            path,
            f"{what} PCD ({encoding}): header says POINTS {md.points}, data holds {len(data)}",
        )
    columns: dict[str, np.ndarray] = {}
    for name, count, size in zip(md.fields, md.count, md.size):
        if name.startswith("#$%&~~") or name == "_":  # PCL padding field
            continue
        if count == 1:
            col = _native(data[name])
        else:
            subs = [data[f"{name}__{k:04d}"] for k in range(count)]
            if encoding.startswith("binary") and encoding != "binary":
                # PCL's binary_compressed stores each field as one N x count plane;
                # pypcd4 slices it as count planes of N, so undo that slicing.
                col = _native(np.concatenate(subs).reshape(len(data), count))
            else:
                col = _native(np.stack(subs, axis=1))
        if name.lower() in ("rgb", "rgba") and count == 1 and size == 4:
            packed = col.view(np.uint32)
            rgb = np.stack(
                [(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1
            ).astype(np.uint8)
            columns["rgb"] = rgb
            if name.lower() == "rgba":
                columns["alpha"] = ((packed >> 24) & 255).astype(np.uint8)
            continue
        columns[name] = col
    return _split_columns(path, columns, "PCD file")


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


_MAX_COLUMNS = 10_000  # columns of a plain (N, k) array: x y z and attributes


def _array_columns(path: Path, arr: np.ndarray, what: str):
    """(points, attributes) from a numeric (N, >=3) array or a structured array."""
    if arr.dtype.names:
        if arr.ndim != 1:
            raise _err(path, f"{what} is a structured array of shape {arr.shape}, expected 1-D")
        for name in arr.dtype.names:
            if name.lower() in ("x", "y", "z"):
                ft = arr.dtype.fields[name][0]
                if ft.kind not in "biuf" or ft.shape:
                    raise _err(path, f"{what}: field {name!r} has dtype {ft}, expected one number per point")
        columns = {}
        for name in arr.dtype.names:
            col = np.asarray(arr[name])
            if col.ndim == 1 or (col.ndim == 2 and col.shape[0] == arr.shape[0]):
                columns[name] = _native(col)
        return _split_columns(path, columns, what)
    if arr.dtype.kind not in "biuf":
        raise _err(path, f"{what} has non-numeric dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise _err(path, f"{what} has shape {arr.shape}, expected (N, 3) or (N, >3) with x y z first")
    if arr.shape[1] > _MAX_COLUMNS:
        raise _err(path, f"{what} has shape {arr.shape}: more than {_MAX_COLUMNS} columns is not a point cloud")
    points = arr[:, :3].astype(np.float64)
    attrs = {f"col{j}": _native(arr[:, j]) for j in range(3, arr.shape[1])} if len(arr) else {}
    return points, attrs


def _check_magic(path: Path, magic: bytes, what: str) -> None:
    with open(path, "rb") as fh:
        head = fh.read(len(magic))
    if head != magic:
        raise _err(path, f"not a valid {what} file (missing the {what} signature)")


_NPY_MAX_HEADER = 10_000  # numpy's own max_header_size


def _npy_header(fh, total: int) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) from the header of a .npy stream of ``total`` bytes positioned at its
    start; leaves the stream at the first data byte. Raises ValueError / EOFError for a bad
    header. The header length is checked first: numpy reads that many bytes before it
    validates them (a flipped version byte makes it a 32-bit length)."""
    start = fh.read(12)
    if len(start) < 10 or start[:6] != b"\x93NUMPY":
        raise ValueError("no .npy signature")
    if start[6] == 1:
        hstart, (hlen,) = 10, struct.unpack_from("<H", start, 8)
    elif start[6] in (2, 3) and len(start) == 12:
        hstart, (hlen,) = 12, struct.unpack_from("<I", start, 8)
    else:
        raise ValueError(f"unsupported .npy format version {start[6]}.{start[7]}")
    if hlen > _NPY_MAX_HEADER or hstart + hlen > total:
        raise ValueError(f"header length {hlen} bytes: more than {_NPY_MAX_HEADER} or past the end of the "
                         f"{total}-byte data")  # fmt: skip
    fh.seek(0)
    fmt = np.lib.format
    version = fmt.read_magic(fh)
    if version == (1, 0):
        shape, _, dtype = fmt.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, _, dtype = fmt.read_array_header_2_0(fh)
    else:
        reader = getattr(fmt, "_read_array_header", None)
        if reader is None:
            from numpy.lib import _format_impl

            reader = _format_impl._read_array_header
        shape, _, dtype = reader(fh, version)
    return tuple(int(d) for d in shape), dtype


def _dtype_text(dtype: np.dtype) -> str:
    text = str(dtype.descr) if dtype.names else dtype.str
    return text if len(text) <= 80 else text[:77] + "..."


def _check_npy_data(path: Path, shape: tuple[int, ...], dtype: np.dtype, avail: int, what: str) -> None:
    """Reject a .npy header whose array cannot fit in the bytes that follow it (checked
    before numpy allocates it) or that holds pickled objects."""
    if dtype.hasobject:
        raise _err(path, "holds Python objects (pickled); only numeric arrays are supported")
    n = 1
    for d in shape:
        n *= d
    nbytes = n * dtype.itemsize
    if nbytes > avail:
        raise _err(
            path,
            f"truncated or corrupt {what}: header says shape {shape} of {_dtype_text(dtype)} ({nbytes} bytes), "
            f"{avail} bytes of data follow",
        )


def _read_npy(path: Path):
    with open(path, "rb") as fh:
        head = fh.read(6)
    if head[:4] == b"PK\x03\x04":
        raise _err(path, "is a .npz archive, not a .npy array: rename it to .npz")
    _check_magic(path, b"\x93NUMPY", ".npy")
    try:
        with open(path, "rb") as fh:
            shape, dtype = _npy_header(fh, path.stat().st_size)
            avail = path.stat().st_size - fh.tell()
    except (ValueError, EOFError, SyntaxError, TypeError) as exc:
        raise _err(path, f"not a valid .npy file ({_one_line(exc)})") from exc
    _check_npy_data(path, shape, dtype, avail, ".npy")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise _err(path, "holds Python objects (pickled); only numeric arrays are supported") from exc
        raise _err(path, f"not a valid .npy file ({_one_line(exc)})") from exc
    except (EOFError, OSError) as exc:
        raise _err(path, f"not a valid .npy file ({_one_line(exc)})") from exc
    return _array_columns(path, arr, "array")


_DEFLATE_MAX_RATIO = 1100  # deflate expands at most ~1032x


def _npz_member_header(path: Path, zf, info, archive_size: int):
    """(shape, dtype) of one .npz member, with its declared sizes checked against the
    archive, or None when the member is not a .npy array."""
    if info.flag_bits & 0x1:
        raise _err(path, f"member {info.filename!r} is encrypted")
    if info.compress_size > archive_size or info.file_size > _DEFLATE_MAX_RATIO * info.compress_size + 1024:
        raise _err(
            path,
            f"corrupt .npz: member {info.filename!r} claims {info.file_size} bytes from {info.compress_size} "
            f"compressed bytes in a {archive_size}-byte archive",
        )
    with zf.open(info) as fh:
        if fh.read(6) != b"\x93NUMPY":
            return None
    with zf.open(info) as fh:
        shape, dtype = _npy_header(fh, info.file_size)
        offset = fh.tell()
    _check_npy_data(path, shape, dtype, info.file_size - offset, f".npz member {info.filename!r}")
    return shape, dtype


def _npz_member(path: Path, zf, info) -> np.ndarray:
    with zf.open(info) as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


def _read_npz(path: Path):
    import zipfile
    import zlib

    with open(path, "rb") as fh:
        head = fh.read(6)
    if head == b"\x93NUMPY":
        raise _err(path, "is a single .npy array, not a .npz archive: rename it to .npy")
    _check_magic(path, b"PK\x03\x04", ".npz")
    size = path.stat().st_size
    bad = (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError, NotImplementedError, RuntimeError,
           struct.error, UnicodeDecodeError, SyntaxError, TypeError)  # fmt: skip
    try:
        zf = zipfile.ZipFile(path)
    except (ValueError, *bad) as exc:
        raise _err(path, f"not a valid .npz file ({_one_line(exc)})") from exc
    with zf:
        try:
            members = {}
            for info in zf.infolist():  # numpy's keys: member names without '.npy'
                members[info.filename[:-4] if info.filename.endswith(".npy") else info.filename] = info
            keys = list(members)
            key = next((k for k in ("points", "xyz") if k in keys), None)
            if key is None:
                if len(keys) != 1:
                    raise _err(
                        path,
                        f"holds {len(keys)} arrays ({', '.join(keys) or 'none'}) and none is named "
                        "'points' or 'xyz': cannot tell which one is the cloud",
                    )
                key = keys[0]
            if _npz_member_header(path, zf, members[key], size) is None:
                raise _err(path, f"member {members[key].filename!r} is not a .npy array")
            main = _npz_member(path, zf, members[key])
            points, attrs = _array_columns(path, main, f"array {key!r}")
            n = points.shape[0]
            for other in keys:
                if other == key or other in attrs:
                    continue
                header = _npz_member_header(path, zf, members[other], size)
                if header is None:
                    continue
                shape, dtype = header
                if dtype.kind in "biuf" and len(shape) >= 1 and shape[0] == n:
                    attrs[other] = _native(_npz_member(path, zf, members[other]))
        except ValueError as exc:
            if isinstance(exc, InputError):
                raise
            if "pickle" in str(exc).lower():
                raise _err(path, "holds Python objects (pickled); only numeric arrays are supported") from exc
            raise _err(path, f"corrupt .npz ({_one_line(exc)})") from exc
        except bad as exc:
            raise _err(path, f"corrupt .npz ({_one_line(exc)})") from exc
    return points, attrs


_TOKEN_SPLIT = re.compile(r"[,;\s]+")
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


_LAS_DIMS = (
    "intensity", "return_number", "number_of_returns", "classification",
    "gps_time", "red", "green", "blue", "nir", "point_source_id",
)  # fmt: skip


_LAZ_MAX_RATIO = 10_000  # LAZ of identical points compresses ~2800x; real scans 5-15x


def _check_las_header(path: Path, size: int) -> None:
    """Check the sizes in a LAS/LAZ header against the file before laspy reads it: header
    and VLR sizes, the point count x record length (and, for LAZ, the chunk table), so
    that a corrupt header is a clear error, not a giant allocation or a decoder abort."""
    with open(path, "rb") as fh:
        head = fh.read(375)
        if len(head) < 227 or head[:4] != b"LASF":
            raise _err(path, "not a LAS file (missing the LASF signature or header shorter than 227 bytes)")
        minor = head[25]
        header_size, point_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
        point_format, record_length, legacy_count = struct.unpack_from("<BHI", head, 104)
        if header_size < {3: 235}.get(minor, 375 if minor >= 4 else 227) or header_size > size:
            raise _err(path, f"corrupt LAS header: header size {header_size} bytes (file: {size})")
        if point_offset < header_size or point_offset > size:
            raise _err(path, f"corrupt LAS header: offset to point data {point_offset} outside "
                             f"{header_size}..{size}")  # fmt: skip
        if n_vlrs * 54 > point_offset - header_size:
            raise _err(path, f"corrupt LAS header: {n_vlrs} VLRs cannot fit in the "
                             f"{point_offset - header_size} bytes before the points")  # fmt: skip
        laszip_vlr = None
        pos = header_size
        for _ in range(n_vlrs):
            fh.seek(pos)
            vlr = fh.read(54)
            (length,) = struct.unpack_from("<H", vlr, 20)
            if pos + 54 + length > point_offset:
                raise _err(path, f"corrupt LAS header: a VLR of {length} bytes at {pos} runs past the "
                                 f"point data at {point_offset}")  # fmt: skip
            if vlr[2:18].rstrip(b"\x00") == b"laszip encoded" and length >= 16:
                laszip_vlr = fh.read(length)
            pos += 54 + length
        count = legacy_count
        if minor >= 4 and header_size >= 375:
            n_evlrs = struct.unpack_from("<I", head, 243)[0]
            evlr_offset = struct.unpack_from("<Q", head, 235)[0]
            count = struct.unpack_from("<Q", head, 247)[0]
            if n_evlrs:
                if evlr_offset < point_offset or evlr_offset + 60 * n_evlrs > size:
                    raise _err(path, f"corrupt LAS header: {n_evlrs} extended VLRs at {evlr_offset} do not fit "
                                     f"in the {size}-byte file")  # fmt: skip
                pos = evlr_offset
                for _ in range(n_evlrs):
                    fh.seek(pos)
                    (length,) = struct.unpack_from("<Q", fh.read(60).ljust(60, b"\x00"), 20)
                    pos += 60 + length
                    if pos > size:
                        raise _err(path, f"corrupt LAS file: an extended VLR of {length} bytes runs past "
                                         f"the end of the file")  # fmt: skip
        row = max(record_length, 1)
        data = size - point_offset
        compressed = bool(point_format & 0xC0)
        if not compressed:
            if count * row > data:
                raise _err(path, f"truncated LAS: header says {count} points of {record_length} bytes "
                                 f"({count * row} bytes), {data} bytes follow the header")  # fmt: skip
            return
        if count * row > _LAZ_MAX_RATIO * data + (1 << 20):
            raise _err(path, f"corrupt LAZ header: {count} points of {record_length} bytes cannot come from "
                             f"{data} compressed bytes")  # fmt: skip
        if laszip_vlr is None:
            raise _err(path, "corrupt LAZ: compressed point format but no 'laszip encoded' VLR")
        compressor, items = _laz_items(path, laszip_vlr, record_length)
        if count == 0 or compressor == 1 or data < 8:  # 1: pointwise, no chunks and no chunk table
            return
        fh.seek(point_offset)
        (table,) = struct.unpack("<q", fh.read(8))
        if table == -1 and size >= 8:  # written at the end by a writer that could not seek back
            fh.seek(size - 8)
            (table,) = struct.unpack("<q", fh.read(8))
        if table < point_offset + 8 or table + 8 > size:
            raise _err(path, f"corrupt LAZ: chunk table offset {table} outside the point data "
                             f"({point_offset + 8}..{size - 8})")  # fmt: skip
        fh.seek(table)
        _, n_chunks = struct.unpack("<II", fh.read(8))
        if n_chunks > table - point_offset:
            raise _err(path, f"corrupt LAZ: chunk table lists {n_chunks} chunks in {table - point_offset} "
                             "bytes of compressed points")  # fmt: skip
        try:
            import lazrs
        except ImportError:
            return  # laspy reports the missing backend
        try:  # the decoder sizes its buffers from the table: check it first
            vlr = lazrs.LazVlr(laszip_vlr)
            fh.seek(point_offset)
            chunks = lazrs.read_chunk_table(fh, vlr)
        except (KeyboardInterrupt, SystemExit, MemoryError):
            raise
        except BaseException as exc:  # LazrsError, or a pyo3 PanicException (a BaseException)
            raise _err(path, f"corrupt LAZ chunk table ({_one_line(exc)})") from exc
        if chunks is None:
            return
        total_bytes = sum(int(b) for _, b in chunks)
        total_points = sum(int(c) for c, _ in chunks)
        if total_bytes > table - point_offset - 8:
            raise _err(path, f"corrupt LAZ: chunk table lists {total_bytes} compressed bytes, the file has "
                             f"{table - point_offset - 8}")  # fmt: skip
        if count > total_points:
            raise _err(path, f"corrupt LAZ: header says {count} points, the chunk table holds {total_points}")
        _check_laz_chunks(path, fh, items, compressor, chunks, point_offset + 8, record_length)


# LASzip item types of a fixed size: POINT10 GPSTIME11 RGB12 WAVEPACKET13 POINT14 RGB14 RGBNIR14
# WAVEPACKET14 (BYTE 0 and BYTE14 14 are extra bytes, of the declared size)
_LAZ_ITEM_SIZES = {6: 20, 7: 8, 8: 6, 9: 29, 10: 30, 11: 6, 12: 8, 13: 29}
# LASzip v3 ("layered") items: number of layers whose byte counts open each chunk
_LAZ_LAYERS = {10: lambda size: 9, 11: lambda size: 1, 12: lambda size: 2, 13: lambda size: 1, 14: lambda size: size}


def _laz_items(path: Path, laszip_vlr: bytes, record_length: int) -> tuple[int, list[tuple[int, int, int]]]:
    """(compressor, items) of the 'laszip encoded' VLR, checked: the decoder trusts each
    item's own size (not the declared one) and picks its layout from the compressor."""
    if len(laszip_vlr) < 34:
        raise _err(path, "corrupt LAZ: 'laszip encoded' VLR shorter than 34 bytes")
    (compressor,) = struct.unpack_from("<H", laszip_vlr, 0)
    (n_items,) = struct.unpack_from("<H", laszip_vlr, 32)
    if len(laszip_vlr) < 34 + 6 * n_items or n_items == 0:
        raise _err(path, f"corrupt LAZ: 'laszip encoded' VLR lists {n_items} items in {len(laszip_vlr)} bytes")
    items = [struct.unpack_from("<HHH", laszip_vlr, 34 + 6 * i) for i in range(n_items)]
    for kind, size, _ in items:
        natural = _LAZ_ITEM_SIZES.get(kind, size)
        if kind not in _LAZ_ITEM_SIZES and kind not in (0, 14):
            raise _err(path, f"corrupt LAZ: unknown item type {kind} in the 'laszip encoded' VLR")
        if size != natural or size == 0:
            raise _err(path, f"corrupt LAZ: item type {kind} declared {size} bytes, it has {natural}")
    if sum(size for _, size, _ in items) != record_length:
        raise _err(path, f"corrupt LAZ: items of {sum(size for _, size, _ in items)} bytes for "
                         f"{record_length}-byte points")  # fmt: skip
    layered = [kind in _LAZ_LAYERS for kind, _, _ in items]
    if compressor not in (1, 2, 3) or (compressor == 3) != all(layered) or (compressor < 3 and any(layered)):
        raise _err(path, f"corrupt LAZ: compressor {compressor} does not fit item types "
                         f"{[kind for kind, _, _ in items]}")  # fmt: skip
    return compressor, items


def _check_laz_chunks(path: Path, fh, items, compressor: int, chunks, start: int, record_length: int) -> None:
    """The LAZ decoder reserves a chunk's points x point size, and for layered (LAS 1.4
    point formats) items each layer's declared byte count, before reading them: check
    both against the chunk's compressed bytes, so a corrupt file cannot make it allocate
    gigabytes (or abort the process when the allocation fails)."""
    item_size = max(sum(size for _, size, _ in items), record_length, 1)
    layered = compressor == 3
    n_layers = sum(_LAZ_LAYERS[kind](size) for kind, size, _ in items if kind in _LAZ_LAYERS)
    raw_first = sum(size for _, size, _ in items)
    for k, (n_points, n_bytes) in enumerate(chunks):
        n_points, n_bytes = int(n_points), int(n_bytes)
        if n_points * item_size > _LAZ_MAX_RATIO * n_bytes + (64 << 20):
            raise _err(path, f"corrupt LAZ: chunk {k} of {n_points} points cannot come from {n_bytes} bytes")
        if layered and n_bytes:
            head = raw_first + 4 + 4 * n_layers
            fh.seek(start + raw_first)
            block = fh.read(4 + 4 * n_layers)
            if head > n_bytes or len(block) < 4 + 4 * n_layers:
                raise _err(path, f"corrupt LAZ: chunk {k} ({n_bytes} bytes) is shorter than its layer table")
            in_chunk, *layers = struct.unpack(f"<I{n_layers}I", block)
            if in_chunk > n_points or sum(layers) > n_bytes - head:
                raise _err(path, f"corrupt LAZ: chunk {k} declares {in_chunk} points and {sum(layers)} bytes of "
                                 f"layers in {n_bytes - head} bytes")  # fmt: skip
        start += n_bytes


def _read_las(path: Path):
    try:
        import laspy
    except ImportError as exc:
        raise _err(path, f"reading .las/.laz needs laspy: {_LAS_HINT}") from exc
    _check_las_header(path, path.stat().st_size)
    try:
        las = laspy.read(str(path))
    except (KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except BaseException as exc:  # laspy errors, lazrs errors and pyo3 PanicExceptions
        text = str(exc)
        no_backend = "LazBackend" in text or "lazrs" in text.lower() or "laszip" in text.lower()
        if no_backend and path.suffix.lower() == ".laz" and not laspy.LazBackend.detect_available():
            raise _err(path, f"reading .laz needs the lazrs backend: {_LAS_HINT}") from exc
        raise _err(path, f"corrupt or truncated LAS/LAZ ({_one_line(exc)})") from exc
    points = np.column_stack(
        [np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64),
         np.asarray(las.z, dtype=np.float64)]
    )  # fmt: skip
    wanted = set(_LAS_DIMS) | set(las.point_format.extra_dimension_names)
    columns: dict[str, np.ndarray] = {}
    for name in las.point_format.dimension_names:
        if name in wanted:
            columns[name] = _native(np.asarray(las[name]))
    attrs = _group_attributes(columns)
    if "gps_time" in attrs and "time" not in attrs:
        attrs["time"] = attrs.pop("gps_time")
    return points, attrs


_READERS: dict[str, Callable[[Path], tuple[np.ndarray, dict[str, np.ndarray]]]] = {
    ".bin": _read_kitti_bin,
    ".pcd.bin": _read_nuscenes_bin,
    ".pcd": _read_pcd,
    ".ply": _read_ply,
    ".npy": _read_npy,
    ".npz": _read_npz,
    ".xyz": _read_text,
    ".txt": _read_text,
    ".csv": _read_text,
    ".las": _read_las,
    ".laz": _read_las,
}


def read_cloud(path: str | os.PathLike) -> PointCloudData:
    """Read a point cloud file (format from the suffix, see :data:`SUPPORTED_FORMATS`).

    Returns :class:`PointCloudData` with (N, 3) float64 ``points`` exactly as stored.
    Raises :class:`InputError` for a missing, empty, unknown, corrupt or truncated file.
    """
    p = _as_path(path)
    if not p.exists():
        raise _err(p, "file not found")
    if p.is_dir():
        raise _err(p, "is a directory, not a point-cloud file")
    fmt = detect_format(p)
    try:
        size = p.stat().st_size
        if size == 0:
            raise _err(p, "file is empty (0 bytes)")
        points, attrs = _READERS[fmt](p)
    except (InputError, MemoryError, KeyboardInterrupt):
        raise
    except OSError as exc:
        raise _err(p, f"cannot read file ({exc.strerror or _one_line(exc)})") from exc
    except Exception as exc:  # any other parser failure is a bad file, not a crash
        raise _err(p, f"cannot parse as {fmt} ({_one_line(exc)})") from exc
    return PointCloudData(points, attrs, p)


def read_points(path: str | os.PathLike) -> np.ndarray:
    """Just the (N, 3) float64 coordinates of :func:`read_cloud`."""
    return read_cloud(path).points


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


# --------------------------------------------------------------------- transforms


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

