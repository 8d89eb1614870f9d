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
_PCD_MAX_HEADER_LINE = 1 << 16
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
    if not lines or not lines[-1].startswith("DATA"):
        raise _err(path, "invalid PCD header: no DATA line in the first 10 header lines "
                         "(VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS DATA)")  # fmt: skip
    try:
        md = MetaData.parse_header(lines)
    except Exception as exc:
        if type(exc).__name__ == "ValidationError":
            raise _err(path, _pcd_header_problem(exc)) from exc
        raise _err(path, f"invalid PCD header ({_one_line(exc)})") from exc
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


def _read_ply(path: Path):
    import plyfile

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


def _array_columns(path: Path, arr: np.ndarray, what: str):
    """(points, attributes) from a numeric (N, >=3) array or a structured array."""
    if arr.dtype.names:
        columns = {}
        for name in arr.dtype.names:
            col = np.asarray(arr[name])
            if col.ndim == 1 or (col.ndim == 2 and col.shape[0] == arr.shape[0]):
                columns[name] = _native(col)
        if arr.ndim != 1:
            raise _err(path, f"{what} is a structured array of shape {arr.shape}, expected 1-D")
        return _split_columns(path, columns, what)
    if arr.dtype.kind not in "biuf":
        raise _err(path, f"{what} has non-numeric dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise _err(path, f"{what} has shape {arr.shape}, expected (N, 3) or (N, >3) with x y z first")
    points = arr[:, :3].astype(np.float64)
    attrs = {f"col{j}": _native(arr[:, j]) for j in range(3, arr.shape[1])}
    return points, attrs


def _check_magic(path: Path, magic: bytes, what: str) -> None:
    with open(path, "rb") as fh:
        head = fh.read(len(magic))
    if head != magic:
        raise _err(path, f"not a valid {what} file (missing the {what} signature)")


def _read_npy(path: Path):
    with open(path, "rb") as fh:
        head = fh.read(6)
    if head[:4] == b"PK\x03\x04":
        raise _err(path, "is a .npz archive, not a .npy array: rename it to .npz")
    _check_magic(path, b"\x93NUMPY", ".npy")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise _err(path, "holds Python objects (pickled); only numeric arrays are supported") from exc
        raise _err(path, f"not a valid .npy file ({_one_line(exc)})") from exc
    except (EOFError, OSError) as exc:
        raise _err(path, f"not a valid .npy file ({_one_line(exc)})") from exc
    return _array_columns(path, arr, "array")


def _read_npz(path: Path):
    with open(path, "rb") as fh:
        head = fh.read(6)
    if head == b"\x93NUMPY":
        raise _err(path, "is a single .npy array, not a .npz archive: rename it to .npy")
    _check_magic(path, b"PK\x03\x04", ".npz")
    try:
        archive = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:
        raise _err(path, f"not a valid .npz file ({_one_line(exc)})") from exc
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise _err(path, "not a valid .npz archive")
    with archive:
        keys = list(archive.files)
        key = next((k for k in ("points", "xyz") if k in keys), None)
        if key is None:
            if len(keys) != 1:
                raise _err(
                    path,
                    f"holds {len(keys)} arrays ({', '.join(keys) or 'none'}) and none is named "
                    "'points' or 'xyz': cannot tell which one is the cloud",
                )
            key = keys[0]
        try:
            main = archive[key]
            points, attrs = _array_columns(path, main, f"array {key!r}")
            n = points.shape[0]
            for other in keys:
                if other == key or other in attrs:
                    continue
                extra = archive[other]
                if extra.dtype.kind in "biuf" and extra.ndim >= 1 and extra.shape[0] == n:
                    attrs[other] = _native(extra)
        except ValueError as exc:
            if "pickle" in str(exc).lower():
                raise _err(path, "holds Python objects (pickled); only numeric arrays are supported") from exc
            raise _err(path, f"corrupt .npz ({_one_line(exc)})") from exc
        except (EOFError, OSError, KeyError) as exc:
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


def _read_las(path: Path):
    try:
        import laspy
    except ImportError as exc:
        raise _err(path, f"reading .las/.laz needs laspy: {_LAS_HINT}") from exc
    try:
        las = laspy.read(str(path))
    except Exception as exc:
        text = str(exc)
        if "LazBackend" in text or "lazrs" in text.lower() or "laszip" in text.lower():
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

