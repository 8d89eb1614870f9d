"""ASPRS ``.las`` / ``.laz`` via laspy (imported lazily; ``.laz`` needs lazrs). The
header, VLRs and (LAZ) chunk table are checked against the file before laspy reads it."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from umereg.io._common import _LAS_HINT, _err, _group_attributes, _native, _one_line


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
