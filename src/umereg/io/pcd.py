"""PCL ``.pcd`` (ascii, binary, binary_compressed), read with pypcd4 (imported lazily)
after the header has been checked against the file size."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from umereg.errors import InputError
from umereg.io._common import _err, _native, _one_line, _split_columns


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
