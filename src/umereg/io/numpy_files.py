"""NumPy ``.npy`` arrays and ``.npz`` archives; every header is checked against the
bytes that follow it before numpy allocates the array."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from umereg.errors import InputError
from umereg.io._common import _array_columns, _check_magic, _err, _native, _one_line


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
