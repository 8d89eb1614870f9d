"""Reliability suite ("answers you can trust"): fuzzed readers, degenerate scenes, scale,
UTM offsets and determinism.

1. Fuzzed readers. For every format ``umereg.io`` reads, a few valid small files are
   mutated with seeded mutations (truncation, byte flips in header and body, wrong header
   fields, absurd counts, NaN/Inf values, zero-size files and fields, wrong dtypes,
   spliced bytes). Every read, in a worker process with a per-case timeout and a capped
   address space (so a giant allocation fails loudly instead of swapping), must end in an
   ``InputError`` with a one-line message naming the file, or in a well-formed cloud
   (``as_points`` gives a finite (N, 3) float64 array, N no more than the file's bytes).
   Default suite: ``CASES`` per class; ``-m slow``: ``SLOW_CASES`` per class.
2. Degenerate scenes through ``umereg.register``: a clear ``InputError`` or a finite rigid
   transform, never another exception, never NaN.
3. Scale (2 M points prepared, and - slow - a 2 M + 2 M pair registered, within stated
   peak-RSS bounds) and UTM offsets.
4. Determinism across thread counts and concurrent calls.

Figures and how to run the slow set: docs/reliability.md. ``python tests/test_reliability.py
--cases 5000 --seed 77`` prints the fuzzing table of the slow set.
"""

from __future__ import annotations

import io
import json
import os
import re
import select
import struct
import subprocess
import sys
import threading
import time
import warnings
import zipfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

CASES = 200  # per format class, default suite
SLOW_CASES = 5000  # per format class, -m slow
CASE_TIMEOUT = 20.0  # seconds per read (a legitimate read of these files takes milliseconds)
ALLOC_MARGIN = 256 << 20  # a worker may allocate this much above its start-up address space

try:
    import laspy  # noqa: F401

    HAVE_LASPY = True
except ImportError:  # pragma: no cover - optional extra
    HAVE_LASPY = False


# ============================================================ 1. fuzzed readers

# ------------------------------------------------------------------ the worker

_WORKER = r"""
import json, os, resource, sys, traceback, warnings
import numpy as np
from umereg.errors import InputError
from umereg.io import read_cloud
from umereg.inputs import as_points
import plyfile, pypcd4  # noqa: F401  (imported before the address space is capped)
try:
    import laspy, lazrs  # noqa: F401
except ImportError:
    pass

def vm_size():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0

margin = int(sys.argv[1])
if margin > 0:
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (vm_size() + margin, hard))

def chain(exc):
    seen = []
    while exc is not None and len(seen) < 20:
        seen.append(type(exc).__name__)
        exc = exc.__cause__ or exc.__context__
    return seen

def error(exc, path):
    msg = str(exc)
    return {"kind": "error", "message": msg[:2000], "chain": chain(exc),
            "one_line": "\n" not in msg and "\r" not in msg and msg.strip() == msg and 0 < len(msg) <= 1000,
            "names_file": os.path.basename(path) in msg}

def check(path):
    size = os.path.getsize(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cloud = read_cloud(path)
            pts = cloud.points
            problems = []
            if not (isinstance(pts, np.ndarray) and pts.dtype == np.float64 and pts.ndim == 2 and pts.shape[1] == 3):
                problems.append(f"points {type(pts).__name__} {getattr(pts, 'dtype', '?')} {getattr(pts, 'shape', '?')}")
            elif len(pts) > size:
                problems.append(f"{len(pts)} points from a file of {size} bytes")
            for key, value in cloud.attributes.items():
                if not isinstance(value, np.ndarray) or value.ndim == 0 or value.shape[0] != len(pts):
                    problems.append(f"attribute {key!r} shape {getattr(value, 'shape', '?')}")
            if problems:
                return {"kind": "bad_cloud", "problems": problems}
            try:
                xyz = as_points(cloud, name="source")
            except InputError as exc:
                return error(exc, path)
            if not (xyz.dtype == np.float64 and xyz.ndim == 2 and xyz.shape[1] == 3 and len(xyz) > 0
                    and np.isfinite(xyz).all()):
                return {"kind": "bad_cloud", "problems": [f"as_points gave {xyz.dtype} {xyz.shape}"]}
            return {"kind": "cloud", "n": int(len(xyz)), "n_raw": int(len(pts))}
    except InputError as exc:
        return error(exc, path)
    except BaseException as exc:  # noqa: BLE001 - this is what the suite looks for
        return {"kind": "crash", "type": type(exc).__name__, "chain": chain(exc),
                "trace": traceback.format_exc()[-3000:]}

print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    path = json.loads(line)["path"]
    sys.stdout.write(json.dumps(check(path)) + "\n")
    sys.stdout.flush()
"""


def _worker_env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_WAIT_POLICY="PASSIVE", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               NUMBA_NUM_THREADS="1", MALLOC_ARENA_MAX="2")  # fmt: skip
    return env


class ReadWorker:
    """A subprocess that reads files with ``read_cloud`` + ``as_points`` and reports the
    outcome; killed and restarted when a read overruns its timeout or the process dies."""

    def __init__(self, margin: int = ALLOC_MARGIN) -> None:
        self.margin = margin
        self.proc: subprocess.Popen | None = None
        self.restarts = 0

    def _start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _WORKER, str(self.margin)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL, text=True, env=_worker_env(), bufsize=1,
        )  # fmt: skip
        line = self._readline(120.0)
        if line is None or not json.loads(line).get("ready"):
            self.close()
            raise RuntimeError("fuzz worker did not start")

    def _readline(self, timeout: float) -> str | None:
        assert self.proc is not None and self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            return None
        line = self.proc.stdout.readline()
        return line or None

    def read(self, path: Path, timeout: float = CASE_TIMEOUT) -> dict:
        if self.proc is None or self.proc.poll() is not None:
            self._start()
        assert self.proc is not None and self.proc.stdin is not None
        t0 = time.perf_counter()
        try:
            self.proc.stdin.write(json.dumps({"path": str(path)}) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            pass
        line = self._readline(timeout)
        elapsed = time.perf_counter() - t0
        if line is None:
            died = self.proc.poll() is not None
            code = self.proc.returncode
            self.close()
            self.restarts += 1
            if died:
                return {"kind": "died", "returncode": code, "seconds": elapsed}
            return {"kind": "hang", "seconds": elapsed}
        out = json.loads(line)
        out["seconds"] = elapsed
        return out

    def close(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()  # our own child, by its handle
            self.proc.wait()
            for stream in (self.proc.stdin, self.proc.stdout):
                try:
                    stream.close()
                except (OSError, AttributeError):
                    pass
            self.proc = None


def is_failure(out: dict) -> str | None:
    """Why an outcome breaks the contract, or None."""
    kind = out["kind"]
    if kind == "cloud":
        return None
    if kind == "error":
        if "MemoryError" in out["chain"]:
            return "allocation attempt (MemoryError under the address-space cap)"
        if not out["one_line"]:
            return "message is not one line"
        if not out["names_file"]:
            return "message does not name the file"
        return None
    return kind


# ------------------------------------------------------------- valid seed files

N_SEED = 48  # points per seed file: small files, fast reads


@dataclass
class Seed:
    """A valid file and where its header ends (the body starts)."""

    name: str
    data: bytes
    header_end: int
    meta: dict = field(default_factory=dict)


def _xyz(rng: np.random.Generator, n: int = N_SEED) -> np.ndarray:
    return np.round(rng.normal(scale=10.0, size=(n, 3)), 3)


def _pcd_header(fields, sizes, types, counts, n, data, width=None, height=1) -> bytes:
    width = n // height if width is None else width
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\n"
        f"TYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\n"
        f"WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


_PCD_LAYOUTS = [  # (fields, sizes, types, counts)
    (["x", "y", "z", "intensity", "ring"], [4, 4, 4, 4, 2], ["F", "F", "F", "F", "U"], [1, 1, 1, 1, 1]),
    (["x", "y", "z", "rgb", "sig", "_"], [8, 8, 8, 4, 4, 1], ["F", "F", "F", "U", "F", "U"], [1, 1, 1, 1, 3, 2]),
]


def _pcd_record_dtype(fields, sizes, types, counts) -> np.dtype:
    kinds = {"F": "f", "U": "u", "I": "i"}
    parts = []
    for j, (f, s, t, c) in enumerate(zip(fields, sizes, types, counts)):
        dt = f"<{kinds[t]}{s}"
        parts.append((f if f != "_" else f"pad{j}", dt) if c == 1 else (f if f != "_" else f"pad{j}", dt, (c,)))
    return np.dtype(parts)


def _pcd_seeds(rng: np.random.Generator, encoding: str) -> list[Seed]:
    import lzf

    seeds = []
    for k, (fields, sizes, types, counts) in enumerate(_PCD_LAYOUTS):
        n = N_SEED
        rec = np.zeros(n, _pcd_record_dtype(fields, sizes, types, counts))
        xyz = _xyz(rng, n)
        rec["x"], rec["y"], rec["z"] = xyz.T
        for name in rec.dtype.names[3:]:
            rec[name] = rng.integers(0, 200, size=rec[name].shape)
        header = _pcd_header(fields, sizes, types, counts, n, encoding)
        if encoding == "ascii":
            rows = []
            for r in rec:
                vals = []
                for name in rec.dtype.names:
                    v = np.atleast_1d(r[name])
                    vals.extend(f"{x:.6g}" if np.issubdtype(v.dtype, np.floating) else str(int(x)) for x in v)
                rows.append(" ".join(vals))
            body = ("\n".join(rows) + "\n").encode()
        elif encoding == "binary":
            body = rec.tobytes()
        else:  # PCL layout: one plane per field
            planes = b"".join(np.ascontiguousarray(rec[name]).tobytes() for name in rec.dtype.names)
            comp = lzf.compress(planes, 2 * len(planes) + 64)
            assert comp is not None
            body = struct.pack("<II", len(comp), len(planes)) + comp
        seeds.append(Seed(f"pcd_{encoding}_{k}", header + body, len(header),
                          {"n": n, "layout": k, "row": rec.dtype.itemsize}))  # fmt: skip
    return seeds


def _ply_seeds(rng: np.random.Generator, text: bool) -> list[Seed]:
    import plyfile

    seeds = []
    n = N_SEED
    for k, byte_order in enumerate(["<", ">"]):
        verts = np.zeros(n, [("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "f4"), ("red", "u1"),
                             ("green", "u1"), ("blue", "u1")])  # fmt: skip
        verts["x"], verts["y"], verts["z"] = _xyz(rng, n).T
        verts["intensity"] = rng.random(n)
        for c in ("red", "green", "blue"):
            verts[c] = rng.integers(0, 256, n)
        elements = [plyfile.PlyElement.describe(verts, "vertex")]
        if k == 1:  # a mesh: list property, forces the general (plyfile) reader
            faces = np.array([(rng.integers(0, n, 3),) for _ in range(16)], dtype=[("vertex_indices", "i4", (3,))])
            elements.append(plyfile.PlyElement.describe(faces, "face"))
        buf = io.BytesIO()
        plyfile.PlyData(elements, text=text, byte_order=byte_order).write(buf)
        data = buf.getvalue()
        seeds.append(Seed(f"ply_{'ascii' if text else 'binary'}_{k}", data, data.index(b"end_header\n") + 11,
                          {"n": n}))  # fmt: skip
    return seeds


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _npy_arrays(rng: np.random.Generator) -> list[np.ndarray]:
    n = N_SEED
    a = np.column_stack([_xyz(rng, n), rng.random(n)])
    b = _xyz(rng, n).astype(np.float32)
    c = np.zeros(n, [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<f4")])
    c["x"], c["y"], c["z"] = _xyz(rng, n).T
    return [a, b, c]


def _npy_seeds(rng: np.random.Generator) -> list[Seed]:
    seeds = []
    for k, arr in enumerate(_npy_arrays(rng)):
        data = _npy_bytes(arr)
        seeds.append(Seed(f"npy_{k}", data, data.index(b"\n") + 1, {"array": arr}))
    return seeds


def _zip(members: dict[str, bytes], compressed: bool) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _npz_seeds(rng: np.random.Generator) -> list[Seed]:
    n = N_SEED
    pts = _xyz(rng, n)
    members_a = {"points.npy": _npy_bytes(pts), "normals.npy": _npy_bytes(rng.normal(size=(n, 3)))}
    members_b = {"xyz.npy": _npy_bytes(pts.astype(np.float32)), "meta.npy": _npy_bytes(np.arange(3))}
    out = []
    for k, (members, comp) in enumerate([(members_a, False), (members_b, True)]):
        data = _zip(members, comp)
        out.append(Seed(f"npz_{k}", data, 30, {"members": members, "compressed": comp}))
    return out


def _text_seeds(rng: np.random.Generator, suffix: str) -> list[Seed]:
    n = N_SEED
    table = np.column_stack([_xyz(rng, n), np.round(rng.random(n), 3)])
    if suffix == ".csv":
        head = "x,y,z,intensity\n"
        body = "".join(",".join(f"{v:.6g}" for v in row) + "\n" for row in table)
    elif suffix == ".txt":
        head = f"# exported\n{n}\n"
        body = "".join("\t".join(f"{v:.6g}" for v in row) + "\n" for row in table)
    else:
        head = "// x y z intensity\n"
        body = "".join(" ".join(f"{v:.6g}" for v in row) + "\n" for row in table)
    data = (head + body).encode()
    seeds = [Seed(f"text{suffix}", data, len(head), {"n": n})]
    # a second dialect: BOM, CRLF line ends, ';' separators, a header of names
    head2 = "\ufeffx;y;z;intensity\r\n"
    body2 = "".join(";".join(f"{v:.6g}" for v in row) + "\r\n" for row in table)
    seeds.append(Seed(f"text{suffix}_crlf", (head2 + body2).encode("utf-8"), len(head2.encode("utf-8")), {"n": n}))
    return seeds


def _raw_seeds(rng: np.random.Generator, ncols: int) -> list[Seed]:
    data = np.column_stack([_xyz(rng, N_SEED), rng.random((N_SEED, ncols - 3))]).astype("<f4")
    return [Seed(f"raw{ncols}", data.tobytes(), 0, {"ncols": ncols})]


def _las_seeds(rng: np.random.Generator, compressed: bool) -> list[Seed]:
    import laspy

    seeds = []
    for k, (fmt, version) in enumerate([(3, "1.2"), (6, "1.4")]):
        header = laspy.LasHeader(point_format=fmt, version=version)
        header.offsets = np.array([1000.0, 2000.0, 10.0])
        header.scales = np.array([0.001, 0.001, 0.001])
        las = laspy.LasData(header)
        xyz = header.offsets + _xyz(rng, N_SEED)
        las.x, las.y, las.z = xyz.T
        las.intensity = rng.integers(0, 65535, N_SEED).astype(np.uint16)
        las.gps_time = rng.uniform(0, 1000, N_SEED)
        buf = io.BytesIO()
        las.write(buf, do_compress=compressed)
        data = buf.getvalue()
        offset = struct.unpack_from("<I", data, 96)[0]
        seeds.append(Seed(f"{'laz' if compressed else 'las'}_{k}", data, offset, {"version": version}))
    return seeds


# ------------------------------------------------------------------- mutations

EVIL_INTS = ["0", "-1", "1", "2", "3", "47", "49", "96", "1000000000000", "2147483647", "2147483648", "4294967295",
             "4294967296", "9223372036854775807", "9223372036854775808", "18446744073709551616", "1e12", "nan", "abc",
             "", "1.5", "0x10", "-0", "99999999999999999999999999"]  # fmt: skip
EVIL_NUMBERS = ["nan", "NaN", "inf", "-inf", "Infinity", "1e999", "-1e999", "1e308", "1e-320", "0x1p3", "1,5", "--1",
                "1e", ".", "+", "", "abc", "\x00", "1" * 400, "\u00e9", "9" * 30]  # fmt: skip
NAN_INF_F4 = [struct.pack("<f", v) for v in (np.nan, np.inf, -np.inf, 3.0e38)] + [b"\xff\xff\xff\xff", b"\x01\x00\x80\x7f"]
NAN_INF_F8 = [struct.pack("<d", v) for v in (np.nan, np.inf, -np.inf, 1.0e308)] + [b"\xff" * 8]


def _truncate(rng, seed: Seed) -> tuple[bytes, str]:
    data = seed.data
    if len(data) < 2:
        return b"", "truncate to 0 bytes"
    r = rng.random()
    if r < 0.1:
        cut = 0
    elif r < 0.45 and seed.header_end > 0:
        cut = int(rng.integers(1, seed.header_end + 1))
    else:
        cut = int(rng.integers(seed.header_end + 1 if seed.header_end < len(data) - 1 else 1, len(data)))
    cut = min(cut, len(data) - 1)
    return data[:cut], f"truncate at {cut}/{len(data)}"


def _flip(rng, seed: Seed) -> tuple[bytes, str]:
    data = bytearray(seed.data)
    k = int(rng.choice([1, 1, 2, 3, 4, 8, 16, 64]))
    region = rng.choice(["header", "body", "any"]) if seed.header_end > 0 else "any"
    lo, hi = {"header": (0, max(1, seed.header_end)), "body": (min(seed.header_end, len(data) - 1), len(data)),
              "any": (0, len(data))}[region]  # fmt: skip
    where = rng.integers(lo, hi, k)
    for i in where:
        if rng.random() < 0.5:
            data[i] ^= 1 << int(rng.integers(0, 8))
        else:
            data[i] = int(rng.integers(0, 256))
    return bytes(data), f"flip {k} byte(s) in {region} at {sorted(where.tolist())[:8]}"


def _splice(rng, seed: Seed) -> tuple[bytes, str]:
    data = seed.data
    i = int(rng.integers(0, len(data)))
    j = min(len(data), i + int(rng.integers(1, 64)))
    r = rng.random()
    if r < 0.3:
        return data[:i] + data[j:], f"delete bytes {i}:{j}"
    if r < 0.6:
        junk = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        return data[:i] + junk + data[i:], f"insert {len(junk)} random bytes at {i}"
    if r < 0.8:
        return data[:j] + data[i:], f"duplicate bytes {i}:{j}"
    return data + data[i:j] * int(rng.integers(1, 5)), f"append bytes {i}:{j}"


def _replace_token(text: str, rng, pattern: str, values: list[str]) -> tuple[str, str] | None:
    """Replace one whitespace-separated token on the first line starting with ``pattern``."""
    lines = text.split("\n")
    idx = [i for i, line in enumerate(lines) if line.split()[:1] == [pattern]]
    if not idx:
        return None
    i = idx[0]
    words = lines[i].split(" ")
    if len(words) < 2:
        return None
    j = int(rng.integers(1, len(words)))
    new = str(rng.choice(values))
    old = words[j]
    words[j] = new
    lines[i] = " ".join(words)
    return "\n".join(lines), f"{pattern}: token {j} {old!r} -> {new!r}"


def _pcd_header_edit(rng, seed: Seed) -> tuple[bytes, str]:
    head, body = seed.data[: seed.header_end].decode(), seed.data[seed.header_end :]
    n = seed.meta["n"]
    key = str(rng.choice(["WIDTH", "HEIGHT", "POINTS", "POINTS", "POINTS", "SIZE", "TYPE", "COUNT", "COUNT", "FIELDS",
                          "DATA", "VIEWPOINT", "VERSION", "ALL_COUNTS", "DROP", "DUP", "WH"]))  # fmt: skip
    lines = head.split("\n")
    if key == "ALL_COUNTS":  # every count field set to the same value (absurd or mismatched)
        v = str(rng.choice(["0", "1", str(n - 1), str(n + 1), str(2 * n), "1000000000000", "4294967296"]))
        new = [(f"{w.split()[0]} {v}" if w.split()[:1] in (["WIDTH"], ["POINTS"]) else
                ("HEIGHT 1" if w.startswith("HEIGHT") else w)) for w in lines]  # fmt: skip
        return "\n".join(new).encode() + body, f"WIDTH = POINTS = {v}"
    if key == "WH":  # WIDTH x HEIGHT != POINTS, POINTS right
        w, h = int(rng.integers(0, 2 * n)), int(rng.integers(0, 5))
        new = [f"WIDTH {w}" if x.startswith("WIDTH") else (f"HEIGHT {h}" if x.startswith("HEIGHT") else x) for x in lines]
        return "\n".join(new).encode() + body, f"WIDTH {w} HEIGHT {h} (POINTS {n})"
    if key in ("DROP", "DUP"):
        cand = [i for i, x in enumerate(lines) if x and not x.startswith("#") and not x.startswith("DATA")]
        i = int(rng.choice(cand))
        if key == "DROP":
            new = lines[:i] + lines[i + 1 :]
        else:
            new = lines[: i + 1] + lines[i:]
        return "\n".join(new).encode() + body, f"{key.lower()} header line {lines[i]!r}"
    if key == "FIELDS":
        values = ["x", "y", "z", "_", "rgb", "rgba", "normal_x", "", "é", "x y", "intensity"]
    elif key == "SIZE":
        values = ["0", "1", "2", "3", "4", "8", "16", "-4", "1000000000000", "abc"]
    elif key == "TYPE":
        values = ["F", "U", "I", "X", "f", "", "FF"]
    elif key == "COUNT":
        values = ["0", "2", "3", "-1", "100", "65536", "1000000", "1000000000", "1000000000000"]
    elif key == "DATA":
        values = ["ascii", "binary", "binary_compressed", "binaryscompressed", "BINARY", "zip", ""]
    elif key == "VIEWPOINT":
        values = ["nan", "inf", "abc", "1e999", ""]
    elif key == "VERSION":
        values = [".7", "0.5", "abc", ""]
    else:
        values = EVIL_INTS + [str(n - 1), str(n + 1), str(2 * n), str(n * 100)]
    got = _replace_token(head, rng, key, values)
    if got is None:
        return seed.data, "no-op"
    text, what = got
    return text.encode() + body, what


def _pcd_compressed_sizes(rng, seed: Seed) -> tuple[bytes, str]:
    data = bytearray(seed.data)
    at = seed.header_end
    comp, raw = struct.unpack_from("<II", data, at)
    choices = [0, 1, 7, comp - 1, comp + 1, raw - 1, raw + 1, raw * 2, raw * 1000, 2**31, 2**32 - 1]
    which = int(rng.integers(0, 3))
    v1, v2 = int(rng.choice(choices)) % 2**32, int(rng.choice(choices)) % 2**32
    if which == 0:
        struct.pack_into("<I", data, at, v1)
        return bytes(data), f"compressed size {comp} -> {v1}"
    if which == 1:
        struct.pack_into("<I", data, at + 4, v2)
        return bytes(data), f"uncompressed size {raw} -> {v2}"
    struct.pack_into("<II", data, at, v1, v2)
    return bytes(data), f"sizes ({comp}, {raw}) -> ({v1}, {v2})"


def _pcd_values(rng, seed: Seed, encoding: str) -> tuple[bytes, str]:
    """NaN/Inf (or junk, in ASCII) coordinates."""
    if encoding == "ascii":
        return _text_values(rng, seed)
    if encoding == "binary":
        data = bytearray(seed.data)
        row = seed.meta["row"]
        fsize = 4 if seed.meta["layout"] == 0 else 8
        pats = NAN_INF_F4 if fsize == 4 else NAN_INF_F8
        rows = rng.integers(0, seed.meta["n"], int(rng.integers(1, seed.meta["n"] + 1)))
        for r in rows:
            c = int(rng.integers(0, 3))
            data[seed.header_end + r * row + c * fsize : seed.header_end + r * row + (c + 1) * fsize] = pats[
                int(rng.integers(0, len(pats)))]
        return bytes(data), f"NaN/Inf in {len(set(rows.tolist()))} rows"
    return _flip(rng, seed)


def _ply_header_edit(rng, seed: Seed) -> tuple[bytes, str]:
    head, body = seed.data[: seed.header_end].decode("ascii"), seed.data[seed.header_end :]
    n = seed.meta["n"]
    lines = head.split("\n")
    r = rng.random()
    if r < 0.45:  # element counts
        idx = [i for i, x in enumerate(lines) if x.startswith("element")]
        i = int(rng.choice(idx))
        words = lines[i].split()
        v = str(rng.choice(EVIL_INTS + [str(n - 1), str(n + 1), str(2 * n), "1000000000000"]))
        lines[i] = f"element {words[1]} {v}"
        return "\n".join(lines).encode() + body, f"element {words[1]} count {words[2]} -> {v}"
    if r < 0.7:  # property types
        idx = [i for i, x in enumerate(lines) if x.startswith("property")]
        i = int(rng.choice(idx))
        words = lines[i].split()
        types = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "float64", "bogus",
                 "list", ""]  # fmt: skip
        if words[1] == "list":
            j = int(rng.integers(2, 4))
        else:
            j = 1
        old = words[j]
        words[j] = str(rng.choice(types))
        lines[i] = " ".join(words)
        return "\n".join(lines).encode() + body, f"property {words[-1]}: type {old} -> {words[j]}"
    if r < 0.8:  # format line
        fmt = str(rng.choice(["ascii", "binary_little_endian", "binary_big_endian", "binary", "zip"]))
        version = str(rng.choice(["1.0", "2.0", "abc"]))
        lines[1] = f"format {fmt} {version}"
        return "\n".join(lines).encode() + body, f"format -> {fmt} {version}"
    if r < 0.9:  # drop / duplicate / rename a property or element line
        idx = [i for i, x in enumerate(lines) if x.startswith(("property", "element"))]
        i = int(rng.choice(idx))
        op = rng.choice(["drop", "dup", "rename"])
        if op == "drop":
            new = lines[:i] + lines[i + 1 :]
        elif op == "dup":
            new = lines[: i + 1] + lines[i:]
        else:
            words = lines[i].split()
            words[-1 if words[0] == "property" else 1] = str(rng.choice(["x", "y", "vertex", "q", "face", "é"]))
            new = lines[:i] + [" ".join(words)] + lines[i + 1 :]
        return "\n".join(new).encode() + body, f"{op} header line {lines[i]!r}"
    # list counts in a binary body / absurd list lengths
    if b"vertex_indices" in head.encode() and "binary" in lines[1]:
        data = bytearray(seed.data)
        vert_row = 8 * 3 + 4 + 3
        face0 = seed.header_end + n * vert_row
        k = int(rng.integers(0, 16))
        data[face0 + k * 13] = int(rng.choice([0, 1, 4, 200, 255]))
        return bytes(data), f"face {k} list length -> {data[face0 + k * 13]}"
    return _text_values(rng, seed) if "ascii" in lines[1] else _flip(rng, seed)


def _ply_values(rng, seed: Seed, text: bool) -> tuple[bytes, str]:
    if text:
        return _text_values(rng, seed)
    data = bytearray(seed.data)
    row = 8 * 3 + 4 + 3
    rows = rng.integers(0, seed.meta["n"], int(rng.integers(1, seed.meta["n"] + 1)))
    for r in rows:
        c = int(rng.integers(0, 3))
        pat = NAN_INF_F8[int(rng.integers(0, len(NAN_INF_F8)))]
        data[seed.header_end + r * row + 8 * c : seed.header_end + r * row + 8 * c + 8] = pat
    return bytes(data), f"NaN/Inf in {len(set(rows.tolist()))} rows"


def _text_values(rng, seed: Seed) -> tuple[bytes, str]:
    """Replace tokens of the body with NaN/Inf/junk, make rows ragged, add lines."""
    head, body = seed.data[: seed.header_end], seed.data[seed.header_end :].decode("utf-8", errors="replace")
    lines = body.split("\n")
    r = rng.random()
    what = []
    if r < 0.5:
        for _ in range(int(rng.integers(1, 8))):
            i = int(rng.integers(0, max(1, len(lines) - 1)))
            toks = [t for t in lines[i].replace(",", " ").replace("\t", " ").split(" ") if t]
            if not toks:
                continue
            j = int(rng.integers(0, len(toks)))
            if rng.random() < 0.6:
                toks[j] = str(rng.choice(["nan", "NaN", "inf", "-inf", "1e999", "-1e999", "Infinity"]))
            else:
                toks[j] = str(rng.choice(EVIL_NUMBERS))
            sep = "," if b"," in seed.data[seed.header_end :][:200] else " "
            lines[i] = sep.join(toks)
            what.append(f"row {i} col {j} -> {toks[j][:12]!r}")
    elif r < 0.7:
        i = int(rng.integers(0, max(1, len(lines) - 1)))
        toks = lines[i].split()
        lines[i] = " ".join(toks[: int(rng.integers(0, max(1, len(toks))))] if rng.random() < 0.5 else toks + ["1", "2"])
        what.append(f"ragged row {i}")
    elif r < 0.85:
        i = int(rng.integers(0, len(lines)))
        extra = str(rng.choice(["1000000000000", "x y z", "\x00\x01\x02", "# comment", "//", "\ufeff", "1e999",
                                 "nan nan nan", "1 2 3 4 5 6 7 8", " ", "a,b,c"]))  # fmt: skip
        lines.insert(i, extra)
        what.append(f"insert line {extra[:12]!r} at {i}")
    else:
        k = int(rng.integers(0, len(lines)))
        lines = lines[:k]
        what.append(f"keep {k} body lines")
    return head + "\n".join(lines).encode("utf-8", errors="replace"), "; ".join(what) or "no-op"


def _text_header_edit(rng, seed: Seed) -> tuple[bytes, str]:
    body = seed.data[seed.header_end :]
    head = str(rng.choice(["", "x y z\n", "x,y,z,a,b,c,d\n", "1000000000000\n", "0\n", "-5\n", "nan\n",
                           "\ufeffx y z i\n", "\x00\x00\x00\n", "x" * 5000 + "\n", "# only a comment\n",
                           "a b\nc d\n" * 60, "1 2\n"]))  # fmt: skip
    return head.encode("utf-8") + body, f"header -> {head[:20]!r}"


def _raw_values(rng, seed: Seed) -> tuple[bytes, str]:
    ncols = seed.meta["ncols"]
    arr = np.frombuffer(seed.data, "<f4").reshape(-1, ncols).copy()
    r = rng.random()
    if r < 0.4:
        rows = rng.integers(0, len(arr), int(rng.integers(1, len(arr) + 1)))
        arr[rows, rng.integers(0, 3, len(rows))] = rng.choice([np.nan, np.inf, -np.inf, 3e38], len(rows))
        return arr.tobytes(), f"NaN/Inf in {len(set(rows.tolist()))} rows"
    if r < 0.6:  # float64 content (a wrong dtype, size still a multiple of 16)
        data = np.frombuffer(seed.data, "<f4").astype("<f8").tobytes()
        return data, "stored as float64"
    if r < 0.8:  # a feature-file header (int32 dim, int32 n) with absurd or exact values
        dim = int(rng.choice([1, 3, 33, 4096, 2**31 - 1]))
        n = int(rng.choice([0, 1, len(arr), 2**31 - 1, 10**9]))
        return struct.pack("<ii", dim, n) + seed.data[8:], f"feature header dim={dim} n={n}"
    return rng.integers(0, 256, len(seed.data), dtype=np.uint8).tobytes(), "random bytes"


def _npy_header_edit(rng, seed: Seed) -> tuple[bytes, str]:
    data = seed.data
    hlen_end = seed.header_end
    header = data[10:hlen_end].decode("latin1")
    body = data[hlen_end:]
    arr = seed.meta["array"]
    r = rng.random()
    if r < 0.35:
        shape = str(rng.choice(["(1000000000000, 4)", "(1000000000000,)", "(-1, 4)", "(48, 1000000000000)",
                                "(0, 4)", "(0,)", "(48, 3)", "(47, 4)", "(49, 4)", "(48, 4, 1)", "(48,)", "()",
                                "(96, 2)", "(4, 48)", "(9223372036854775807, 4)", "(2**40, 3)", "(48, 0)",
                                "(1000000, 1000000)", "(100000000000000000000, 1)"]))  # fmt: skip
        new = _re_sub(r"'shape': \([^)]*\)", f"'shape': {shape}", header)
        what = f"shape -> {shape}"
    elif r < 0.75:
        descr = str(rng.choice(["'<f4'", "'<f8'", "'>f8'", "'<f2'", "'|O'", "'<U3'", "'|S0'", "'|V0'", "'<c16'",
                                "'|b1'", "'<i8'", "'<M8[s]'", "'<m8'", "'<f16'", "'zz'", "[('x', '<f8', (0,)), "
                                "('y', '<f8', (0,)), ('z', '<f8', (0,))]",
                                "[('x', '|V0'), ('y', '|V0'), ('z', '|V0')]",
                                "[('x', '<f8'), ('y', '<f8'), ('z', '<U8')]",
                                "[('x', '<f8', (2,)), ('y', '<f8'), ('z', '<f8')]",
                                "[('x', '<f8'), ('y', '<f8'), ('z', 'O')]", "[('a', '<f8')]",
                                "[('x', [('p', '<f4')]), ('y', '<f4'), ('z', '<f4')]"]))  # fmt: skip
        new = _re_sub(r"'descr': ('[^']*'|\[.*\])(?=, 'fortran)", f"'descr': {descr}", header)
        if rng.random() < 0.5 and "(" not in descr[:2]:
            new = _re_sub(r"'shape': \([^)]*\)", f"'shape': ({len(arr) * 1000000000000},)", new)
            descr += " and a huge shape"
        what = f"descr -> {descr}"
    elif r < 0.85:
        new = header.replace("False", "True") if "False" in header else header.replace("True", "False")
        what = "fortran_order flipped"
    else:
        junk = str(rng.choice(["{", "{}", "not a dict", "{'descr': '<f8'}", "{'shape': (3, 3)}", "\x00" * 10]))
        new = junk
        what = f"header -> {junk!r}"
    raw = new.encode("latin1")
    raw = raw + b" " * ((-(10 + len(raw) + 1)) % 64) + b"\n"
    version = data[6:8]
    if rng.random() < 0.1:  # another format version: the length field becomes 32-bit
        version = bytes([int(rng.choice([2, 3, 0, 9])), 0])
        what += f", version -> {version[0]}.0"
    if rng.random() < 0.1:  # header length field itself wrong
        hl = int(rng.choice([0, 1, len(raw) - 1, len(raw) + 1, 65535]))
        what += f", header length -> {hl}"
    else:
        hl = len(raw)
    if rng.random() < 0.5 or version[0] == 1:  # keep the 16-bit length field (as a flipped version byte would)
        out = data[:6] + version + struct.pack("<H", hl) + raw + body
    else:
        out = data[:6] + version + struct.pack("<I", hl + 2) + raw + body
    return out, what


def _re_sub(pattern: str, repl: str, text: str) -> str:
    return re.sub(pattern, lambda m: repl, text, count=1)


def _npz_mutation(rng, seed: Seed) -> tuple[bytes, str]:
    members = dict(seed.meta["members"])
    name = str(rng.choice(sorted(members)))
    inner = Seed(name, members[name], members[name].index(b"\n") + 1, {"array": np.load(io.BytesIO(members[name]))})
    r = rng.random()
    if r < 0.5:
        members[name], what = _npy_header_edit(rng, inner)
    elif r < 0.7:
        members[name], what = _truncate(rng, inner)
    elif r < 0.85:
        members[name], what = _flip(rng, inner)
    else:
        op = rng.choice(["drop", "extra", "rename", "empty_archive"])
        if op == "drop":
            members.pop(name)
            what = f"drop member {name}"
        elif op == "extra":
            members["extra.npy"] = _npy_bytes(np.zeros((3, 3)))
            what = "extra member"
        elif op == "rename":
            members[str(rng.choice(["a.npy", "points.txt", "xyz", "../x.npy"]))] = members.pop(name)
            what = f"rename member {name}"
        else:
            members = {}
            what = "empty archive"
    return _zip(members, seed.meta["compressed"]), f"member {name}: {what}"


def _npz_zip_sizes(rng, seed: Seed) -> tuple[bytes, str]:
    """Lie about the member sizes in the zip headers (local and central directory)."""
    data = bytearray(seed.data)
    v = int(rng.choice([0, 1, 2**31, 2**32 - 1, 10**9]))
    targets = []
    i = data.find(b"PK\x03\x04")
    while i >= 0:
        targets.append(("local", i + 18, i + 22))
        i = data.find(b"PK\x03\x04", i + 4)
    i = data.find(b"PK\x01\x02")
    while i >= 0:
        targets.append(("central", i + 20, i + 24))
        i = data.find(b"PK\x01\x02", i + 4)
    kind, comp_at, raw_at = targets[int(rng.integers(0, len(targets)))]
    at = comp_at if rng.random() < 0.5 else raw_at
    struct.pack_into("<I", data, at, v)
    return bytes(data), f"{kind} header {'compressed' if at == comp_at else 'uncompressed'} size -> {v}"


_LAS_FIELDS = {  # name: (offset, struct format), LAS 1.2 / 1.4 public header block
    "header_size": (94, "<H"), "point_offset": (96, "<I"), "n_vlrs": (100, "<I"), "point_format": (104, "<B"),
    "record_length": (105, "<H"), "legacy_count": (107, "<I"), "scale_x": (131, "<d"), "scale_z": (147, "<d"),
    "offset_x": (155, "<d"), "max_x": (179, "<d"), "min_z": (219, "<d"), "version_minor": (25, "<B"),
    "count_14": (247, "<Q"), "n_evlrs": (243, "<I"), "evlr_offset": (235, "<Q"),
}  # fmt: skip


def _las_header_edit(rng, seed: Seed) -> tuple[bytes, str]:
    data = bytearray(seed.data)
    names = [k for k in _LAS_FIELDS if seed.meta["version"] == "1.4" or k not in ("count_14", "n_evlrs", "evlr_offset")]
    name = str(rng.choice(names))
    at, fmt = _LAS_FIELDS[name]
    if fmt == "<d":
        v = float(rng.choice([0.0, -1.0, np.nan, np.inf, 1e308, 1e-300, 1e12]))
    else:
        bits = struct.calcsize(fmt) * 8
        v = int(rng.choice([0, 1, 2, 3, 10, 20, 48, 47, 49, 100, 255, 2**16 - 1, 2**31, 10**12, 2**bits - 1]))
        v %= 2**bits
    struct.pack_into(fmt, data, at, v)
    return bytes(data), f"{name} -> {v}"


def _las_vlr_edit(rng, seed: Seed) -> tuple[bytes, str]:
    """Corrupt the first VLR's record length (or, in a LAZ file, the laszip VLR body)."""
    data = bytearray(seed.data)
    hsize = struct.unpack_from("<H", data, 94)[0]
    if struct.unpack_from("<I", data, 100)[0] == 0 or hsize + 54 > len(data):
        return _flip(rng, seed)
    r = rng.random()
    if r < 0.35:
        v = int(rng.choice([0, 1, 54, 1000, 2**16 - 1]))
        struct.pack_into("<H", data, hsize + 20, v)
        return bytes(data), f"first VLR length -> {v}"
    if r < 0.7 and data[hsize + 2 : hsize + 16] == b"laszip encoded":  # the LAZ item list / chunk size
        body = hsize + 54
        field_at = int(rng.choice([12, 32, 34, 36, 38, 40, 42, 44]))
        v = int(rng.choice([0, 1, 2, 3, 6, 8, 10, 11, 12, 13, 14, 20, 29, 30, 36, 255, 50000, 65535]))
        if field_at == 12:
            v = int(rng.choice([0, 1, 48, 50000, 10**6, 10**8, 2**32 - 1]))
            struct.pack_into("<I", data, body + 12, v)
            return bytes(data), f"laszip chunk size -> {v}"
        struct.pack_into("<H", data, body + field_at, v)
        return bytes(data), f"laszip VLR u16 at {field_at} -> {v}"
    k = int(rng.integers(1, 8))
    for i in rng.integers(hsize + 54, min(len(data), hsize + 54 + 40), k):
        data[i] = int(rng.integers(0, 256))
    return bytes(data), f"flip {k} bytes in the first VLR body"


# class -> (suffix, seed maker, [(weight, mutation)])
Mutation = Callable[[np.random.Generator, Seed], tuple[bytes, str]]


def _classes() -> dict[str, tuple[str, Callable[[np.random.Generator], list[Seed]], list[tuple[float, Mutation]]]]:
    generic: list[tuple[float, Mutation]] = [(3, _truncate), (3, _flip), (2, _splice)]
    out = {
        "kitti_bin": (".bin", lambda r: _raw_seeds(r, 4), generic + [(3, _raw_values)]),
        "nuscenes_bin": (".pcd.bin", lambda r: _raw_seeds(r, 5), generic + [(3, _raw_values)]),
        "pcd_ascii": (".pcd", lambda r: _pcd_seeds(r, "ascii"),
                      generic + [(5, _pcd_header_edit), (2, lambda g, s: _pcd_values(g, s, "ascii"))]),
        "pcd_binary": (".pcd", lambda r: _pcd_seeds(r, "binary"),
                       generic + [(5, _pcd_header_edit), (2, lambda g, s: _pcd_values(g, s, "binary"))]),
        "pcd_binary_compressed": (".pcd", lambda r: _pcd_seeds(r, "binary_compressed"),
                                  generic + [(5, _pcd_header_edit), (3, _pcd_compressed_sizes)]),
        "ply_ascii": (".ply", lambda r: _ply_seeds(r, True),
                      generic + [(5, _ply_header_edit), (3, lambda g, s: _ply_values(g, s, True))]),
        "ply_binary": (".ply", lambda r: _ply_seeds(r, False),
                       generic + [(5, _ply_header_edit), (2, lambda g, s: _ply_values(g, s, False))]),
        "npy": (".npy", _npy_seeds, generic + [(6, _npy_header_edit)]),
        "npz": (".npz", _npz_seeds, generic + [(6, _npz_mutation), (2, _npz_zip_sizes)]),
        "xyz": (".xyz", lambda r: _text_seeds(r, ".xyz"), generic + [(5, _text_values), (2, _text_header_edit)]),
        "txt": (".txt", lambda r: _text_seeds(r, ".txt"), generic + [(5, _text_values), (2, _text_header_edit)]),
        "csv": (".csv", lambda r: _text_seeds(r, ".csv"), generic + [(5, _text_values), (2, _text_header_edit)]),
    }  # fmt: skip
    if HAVE_LASPY:
        out["las"] = (".las", lambda r: _las_seeds(r, False), generic + [(5, _las_header_edit), (2, _las_vlr_edit)])
        out["laz"] = (".laz", lambda r: _las_seeds(r, True), generic + [(5, _las_header_edit), (2, _las_vlr_edit)])
    return out


FORMAT_CLASSES = list(_classes())


def make_cases(cls: str, n_cases: int, seed: int, folder: Path) -> list[tuple[Path, str]]:
    """Write the valid seed files of ``cls`` and ``n_cases`` seeded mutations of them."""
    suffix, make_seeds, mutations = _classes()[cls]
    rng = np.random.default_rng([seed, sum(map(ord, cls))])
    seeds = make_seeds(rng)
    folder.mkdir(parents=True, exist_ok=True)
    cases = []
    for s in seeds:
        path = folder / f"{cls}_{s.name}_valid{suffix}"
        path.write_bytes(s.data)
        cases.append((path, f"{s.name}: valid"))
    weights = np.array([w for w, _ in mutations], float)
    for i in range(n_cases - len(seeds)):
        s = seeds[int(rng.integers(0, len(seeds)))]
        mutate = mutations[int(rng.choice(len(mutations), p=weights / weights.sum()))][1]
        data, what = mutate(rng, s)
        if rng.random() < 0.1 and len(data) > 16:  # a second, generic mutation on top
            second = mutations[int(rng.integers(0, 3))][1]
            data2, what2 = second(rng, Seed(s.name, data, min(s.header_end, len(data) - 1), s.meta))
            data, what = data2, f"{what}; then {what2}"
        path = folder / f"{cls}_{i:05d}{suffix}"
        path.write_bytes(data)
        cases.append((path, f"{s.name}: {what}"))
    return cases


@dataclass
class FuzzReport:
    cls: str
    n: int = 0
    outcomes: Counter = field(default_factory=Counter)
    failures: list = field(default_factory=list)
    seconds: float = 0.0
    slowest: float = 0.0
    slow_cases: list = field(default_factory=list)
    stalls: list = field(default_factory=list)  # timed out once, then read at once: a stalled machine


def fuzz_class(worker: ReadWorker, cls: str, n_cases: int, seed: int, folder: Path) -> FuzzReport:
    report = FuzzReport(cls)
    t0 = time.perf_counter()
    for path, what in make_cases(cls, n_cases, seed, folder):
        out = worker.read(path)
        if out["kind"] == "hang":  # once more in a fresh worker: a loaded machine can stall (a death is never retried)
            again = worker.read(path, timeout=3 * CASE_TIMEOUT)
            if again["kind"] not in ("hang", "died") and again["seconds"] < 1.0:
                report.stalls.append((path.name, out["kind"], round(out["seconds"], 1)))
                out = again
        report.n += 1
        report.outcomes[out["kind"]] += 1
        report.slowest = max(report.slowest, out["seconds"])
        if out["seconds"] > 2.0:
            report.slow_cases.append((path.name, what, round(out["seconds"], 1), out["kind"]))
        why = is_failure(out)
        if why is not None or (what.endswith(": valid") and out["kind"] != "cloud"):
            report.failures.append((path.name, what, why or "valid seed file not read", out))
    report.seconds = time.perf_counter() - t0
    return report


def _describe(report: FuzzReport, k: int = 5) -> str:
    lines = [f"{report.cls}: {len(report.failures)} of {report.n} cases break the contract"]
    for name, what, why, out in report.failures[:k]:
        detail = out.get("trace", "").strip().splitlines()[-1:] or [out.get("message", "")[:300]]
        lines.append(f"  {name} [{what}] -> {why}: {detail[0]}")
    return "\n".join(lines)


@pytest.fixture(scope="module")
def read_worker():
    worker = ReadWorker()
    yield worker
    worker.close()


@pytest.mark.parametrize("cls", FORMAT_CLASSES)
def test_fuzzed_reader(cls, read_worker, tmp_path):
    report = fuzz_class(read_worker, cls, CASES, seed=2024, folder=tmp_path)
    assert report.n == CASES
    assert not report.failures, _describe(report)
    assert report.outcomes["error"] > 0  # the mutations do reach the error paths


@pytest.mark.slow
@pytest.mark.parametrize("cls", FORMAT_CLASSES)
def test_fuzzed_reader_slow(cls, read_worker, tmp_path):
    report = fuzz_class(read_worker, cls, SLOW_CASES, seed=77, folder=tmp_path)
    assert not report.failures, _describe(report)


def test_worker_catches_hangs_and_giant_allocations(tmp_path, monkeypatch):
    """The harness itself: a read that hangs is reported as a hang, one that allocates
    gigabytes for a small file as an allocation attempt."""
    import umereg.io as uio

    sitecustom = tmp_path / "sitecustomize.py"  # patch the readers inside the worker only
    sitecustom.write_text(
        "import time, numpy as np\nimport umereg.io as uio\n"
        "def _hang(path):\n    time.sleep(60)\n"
        "def _alloc(path):\n    np.ones(10**10)\n"
        "uio._READERS['.xyz'] = _hang\nuio._READERS['.csv'] = _alloc\n"
    )
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    (tmp_path / "a.xyz").write_text("1 2 3\n")
    (tmp_path / "a.csv").write_text("1,2,3\n")
    (tmp_path / "a.txt").write_text("1 2 3\n4 5 6\n")
    worker = ReadWorker()
    try:
        assert worker.read(tmp_path / "a.txt")["kind"] == "cloud"
        assert worker.read(tmp_path / "a.xyz", timeout=1.0)["kind"] == "hang"
        out = worker.read(tmp_path / "a.csv")
        assert is_failure(out) is not None and "MemoryError" in str(out), out
        assert worker.read(tmp_path / "a.txt")["kind"] == "cloud"  # restarted after the hang
    finally:
        worker.close()
    assert uio._READERS[".xyz"].__name__ == "_read_text"  # this process is untouched


def _edit_line(data: bytes, start: bytes, new: bytes | None = None, dup: bool = False) -> bytes:
    """Replace (or duplicate) the first header line starting with ``start``."""
    i = data.index(start)
    j = data.index(b"\n", i) + 1
    return data[:i] + (data[i:j] * 2 if dup else new + b"\n") + data[j:]


def _pack(data: bytes, fmt: str, at: int, *values) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, at, *values)
    return bytes(out)


def _laszip_body(data: bytes) -> int:
    return data.index(b"laszip encoded") - 2 + 54


def _chunk_table(data: bytes) -> int:
    return struct.unpack_from("<q", data, struct.unpack_from("<I", data, 96)[0])[0]


# (class, seed file index, edit): each made a giant allocation, an abort or a hang before
# the fixes in umereg.io (docs/reliability.md)
REGRESSIONS = {
    "pcd_dup_header_line": ("pcd_binary", 0, lambda d: _edit_line(d, b"VIEWPOINT", dup=True)),
    "pcd_points_1e12": ("pcd_binary", 0, lambda d: _edit_line(_edit_line(d, b"POINTS", b"POINTS 1000000000000"),
                                                              b"WIDTH", b"WIDTH 1000000000000")),
    "pcd_count_1e9": ("pcd_ascii", 0, lambda d: _edit_line(d, b"COUNT", b"COUNT 1 1 1 1000000000 1")),
    "pcd_lzf_size_4g": ("pcd_binary_compressed", 0,
                        lambda d: _pack(d, "<I", d.index(b"DATA binary_compressed\n") + 27, 2**32 - 1)),
    "ply_binary_count_4g": ("ply_binary", 0, lambda d: d.replace(b"element vertex 48", b"element vertex 4294967295")),
    "ply_ascii_count_1e12": ("ply_ascii", 0, lambda d: d.replace(b"element vertex 48", b"element vertex 1000000000000")),
    "npy_shape_1e12": ("npy", 0, lambda d: d.replace(b"(48, 4)", b"(1000000000000, 4)")),
    "npy_zero_size_fields": ("npy", 2, lambda d: d.replace(b"'<f8'", b"'<f8', (0,)").replace(b"(48,)", b"(1000000000000,)")),
    "npy_version_3": ("npy", 0, lambda d: d[:6] + b"\x03" + d[7:]),
    "npy_empty_1e12_columns": ("npy", 0, lambda d: d.replace(b"(48, 4)", b"(0, 1000000000000)")),
    "las_count_2g": ("las", 0, lambda d: _pack(d, "<I", 107, 2**31)),
    "las_evlrs": ("las", 1, lambda d: _pack(d, "<I", 243, 65535)),
    "laz_chunk_count": ("laz", 0, lambda d: _pack(d, "<I", _chunk_table(d) + 4, 2**31)),
    "laz_vlr_chunk_size": ("laz", 0, lambda d: _pack(d, "<I", _laszip_body(d) + 12, 13_943_632)),
    "laz_item_type": ("laz", 1, lambda d: _pack(d, "<H", _laszip_body(d) + 34, 11)),
    "laz_compressor": ("laz", 1, lambda d: _pack(d, "<H", _laszip_body(d), 1)),
    "laz_layer_size": ("laz", 1, lambda d: _pack(d, "<I", struct.unpack_from("<I", d, 96)[0] + 8 + 30 + 4, 2**31)),
}  # fmt: skip


@pytest.mark.parametrize("name", REGRESSIONS)
def test_fuzzing_regressions_are_clear_errors(name, read_worker, tmp_path):
    cls, k, edit = REGRESSIONS[name]
    if cls not in FORMAT_CLASSES:
        pytest.skip("laspy is not installed")
    suffix, make_seeds, _ = _classes()[cls]
    seed = make_seeds(np.random.default_rng(0))[k]
    data = edit(seed.data)
    assert data != seed.data
    path = tmp_path / f"{name}{suffix}"
    path.write_bytes(data)
    out = read_worker.read(path)
    assert out["kind"] == "error" and is_failure(out) is None, out
    assert out["seconds"] < 5.0, out


# ------------------------------------------------------------- through the CLI


def test_cli_rejects_fuzzed_files_with_one_error_line(tmp_path, read_worker):
    """``umereg register BAD GOOD`` exits non-zero with one ``error:`` line, no traceback."""
    good = tmp_path / "good.npy"
    np.save(good, np.random.default_rng(0).normal(size=(500, 3)))
    bad = []
    for cls in ("kitti_bin", "pcd_binary", "ply_binary", "npy", "csv", "pcd_binary_compressed"):
        cases = make_cases(cls, 40, seed=5, folder=tmp_path / cls)
        for path, what in cases:
            out = read_worker.read(path)
            if out["kind"] == "error":
                bad.append((path, what))
                break
    assert len(bad) == 6
    # one process for all of them: typer's app called in-process, as ``umereg`` would be
    script = (
        "import sys\nfrom typer.testing import CliRunner\nfrom umereg.cli import app\n"
        "runner = CliRunner()\n"
        "for bad in sys.argv[2:]:\n"
        "    r = runner.invoke(app, ['register', bad, sys.argv[1]])\n"
        "    print(repr((r.exit_code, r.output, type(r.exception).__name__)))\n"
    )
    # the first one also through a real ``python -m umereg`` process (stderr, exit code)
    r = subprocess.run([sys.executable, "-m", "umereg", "register", str(bad[0][0]), str(good)], capture_output=True,
                       text=True, timeout=300, env=_worker_env())  # fmt: skip
    assert r.returncode != 0
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in r.stderr, r.stderr
    assert r.stdout == ""
    r = subprocess.run([sys.executable, "-c", script, str(good), *(str(p) for p, _ in bad[1:])], capture_output=True,
                       text=True, timeout=300, env=_worker_env())  # fmt: skip
    assert r.returncode == 0, r.stderr
    results = [eval(line) for line in r.stdout.splitlines()]  # noqa: S307 - our own repr output
    assert len(results) == len(bad) - 1
    for (path, what), (code, output, exc) in zip(bad[1:], results):
        lines = [x for x in output.splitlines() if x.strip()]
        assert code != 0 and exc in ("SystemExit", "Exit"), (path.name, what, code, output)
        assert len(lines) == 1 and lines[0].startswith("error:") and path.name in lines[0], (path.name, what, output)
        assert "Traceback" not in output


# ========================================================= 2. degenerate scenes

DEGEN_KW = {"n_keypoints": 1000, "coloring.kind": "geometric", "selection.n_points": 3000}


def _plane(rng, n=20_000):
    return np.column_stack([rng.uniform(-20, 20, (n, 2)), rng.normal(0, 0.01, n)])


def _corridor(rng, n=20_000):  # two parallel walls 4 m apart, 50 m long
    x = np.where(rng.random(n) < 0.5, -2.0, 2.0) + rng.normal(0, 0.01, n)
    return np.column_stack([x, rng.uniform(-25, 25, n), rng.uniform(0, 3, n)])


def _one_beam(rng, n=2000):  # one ring of a spinning LiDAR on flat ground: a circle
    th = np.sort(rng.uniform(0, 2 * np.pi, n))
    return np.column_stack([10 * np.cos(th), 10 * np.sin(th), np.full(n, -1.7)])


DEGENERATE: dict[str, tuple[Callable[[np.random.Generator], np.ndarray], str | None]] = {
    # name: (cloud maker, regex the error must match, or None: a clear error or a result)
    "plane": (_plane, None),
    "corridor": (_corridor, None),
    "handful": (lambda r: r.uniform(-20, 20, (40, 3)), "at least"),
    "duplicated_5_points": (lambda r: np.tile(np.random.default_rng(3).uniform(-10, 10, (5, 3)), (10_000, 1)),
                            "at least"),
    "one_point_repeated": (lambda r: np.tile([[3.0, -2.0, 1.0]], (10_000, 1)), "spans less"),
    "one_beam": (_one_beam, None),
    "collinear": (lambda r: np.outer(r.uniform(0, 50, 5000), [1.0, 0.5, 0.1]) + 5.0, "line"),
    "collinear_noisy": (lambda r: np.outer(r.uniform(0, 50, 5000), [1.0, 0.5, 0.1]) + r.normal(0, 1e-3, (5000, 3)),
                        "line"),
    "two_blobs": (lambda r: np.concatenate([r.normal(0, 0.01, (3000, 3)), r.normal(30, 0.01, (3000, 3))]), None),
    "sparse_10km": (lambda r: r.uniform(-5000, 5000, (300, 3)), None),
    "mostly_nan": (lambda r: np.where(r.random((20_000, 1)) < 0.999, np.nan, 1.0) * _corridor(r), None),
}  # fmt: skip


def assert_rigid(T: np.ndarray, what: str = "transform") -> None:
    T = np.asarray(T)
    assert T.shape == (4, 4) and T.dtype == np.float64, (what, T.shape, T.dtype)
    assert np.isfinite(T).all(), f"{what} has NaN/Inf: {T}"
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    R = T[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-9 and abs(np.linalg.det(R) - 1.0) < 1e-9, f"{what} not rigid: {R}"


def register_or_clear_error(source, target, **kw):
    """(result, None) or (None, InputError); any other exception fails the test."""
    import umereg
    from umereg.errors import InputError

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            result = umereg.register(source, target, **kw)
        except InputError as exc:
            msg = str(exc)
            assert msg and "\n" not in msg and len(msg) < 500, msg
            return None, exc
    assert_rigid(result.T_target_source, "T_target_source")
    assert_rigid(result.T_target_source_coarse, "T_target_source_coarse")
    assert 0.0 <= result.confidence <= 1.0 and np.isfinite(result.score)
    return result, None


@pytest.mark.parametrize("name", DEGENERATE)
def test_degenerate_scene(name):
    make, must_fail = DEGENERATE[name]
    a, b = make(np.random.default_rng(1)), make(np.random.default_rng(2))
    result, error = register_or_clear_error(a, b, **DEGEN_KW)
    if must_fail is not None:
        assert error is not None, f"{name}: expected a clear error, got a transform"
        assert re.search(must_fail, str(error)), str(error)


@pytest.mark.parametrize("name", ["corridor", "one_beam"])
def test_degenerate_scene_learned_coloring(name):
    """The same with the default (learned) coloring of the outdoor preset."""
    make, _ = DEGENERATE[name]
    register_or_clear_error(make(np.random.default_rng(1)), make(np.random.default_rng(2)), n_keypoints=1000)


def test_degenerate_target_is_named():
    from umereg.errors import DegenerateInputError

    sys.path.insert(0, str(Path(__file__).parent))
    from scenes import sample_scene

    good = sample_scene(np.random.default_rng(0), 20_000)
    _, error = register_or_clear_error(good, DEGENERATE["collinear"][0](np.random.default_rng(1)), **DEGEN_KW)
    assert isinstance(error, DegenerateInputError) and "target" in str(error), error


# ====================================================== 3. scale and UTM offsets

_SCALE_SCRIPT = r"""
import json, resource, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from scenes import sample_scene
n, mode = int(sys.argv[2]), sys.argv[3]
rng = np.random.default_rng(0)
from umereg.geometry import invert_T, make_T, rotation_z, transform_points
T = make_T(rotation_z(120.0), [3.0, -2.0, 0.1])
src = transform_points(invert_T(T), sample_scene(rng, n))
tgt = sample_scene(rng, n) if mode == "register" else None
import umereg
from umereg.config import preset
from umereg.pipeline import Registrar
def _status(key):
    return int(next(l for l in open("/proc/self/status") if l.startswith(key)).split()[1]) * 1024
# the peak of the work below only: the input's generation peaks on its own (Linux: reset VmHWM)
with open("/proc/self/clear_refs", "w") as fh:
    fh.write("5")
base = _status("VmRSS")
t0, c0 = time.perf_counter(), time.process_time()
if mode == "register":
    r = umereg.register(src, tgt)
    out = {"T": r.T_target_source.tolist(), "T_gt": T.tolist(), "confidence": r.confidence}
else:
    p = Registrar(preset("outdoor")).prepare(src)
    out = {"n_sem": len(p.points), "n_keypoints": len(p.keypoints)}
out.update(wall=time.perf_counter() - t0, cpu=time.process_time() - c0, base=base, peak=_status("VmHWM"))
print(json.dumps(out))
"""

GiB = 1 << 30
PREPARE_2M_BOUND = 1.25 * GiB  # measured 0.75 GiB peak (0.13 GiB of it the input and imports)
REGISTER_2M_BOUND = 1.5 * GiB  # measured 0.99 GiB peak (0.32 GiB of it the two inputs and imports)


def _run_scale(n: int, mode: str) -> dict:
    env = _worker_env()
    env.pop("NUMBA_NUM_THREADS", None)
    env.pop("OMP_NUM_THREADS", None)
    r = subprocess.run([sys.executable, "-c", _SCALE_SCRIPT, str(Path(__file__).parent), str(n), mode],
                       capture_output=True, text=True, timeout=900, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_two_million_points_prepare_within_memory_bound():
    out = _run_scale(2_000_000, "prepare")
    assert out["peak"] < PREPARE_2M_BOUND, f"peak RSS {out['peak'] / GiB:.2f} GiB (base {out['base'] / GiB:.2f})"
    assert out["n_sem"] > 10_000 and out["n_keypoints"] > 100


@pytest.mark.slow
def test_two_million_point_pair_registers_within_memory_bound():
    from umereg.metrics import registration_errors

    out = _run_scale(2_000_000, "register")
    assert out["peak"] < REGISTER_2M_BOUND, f"peak RSS {out['peak'] / GiB:.2f} GiB (base {out['base'] / GiB:.2f})"
    assert_rigid(np.array(out["T"]))
    rre, rte = registration_errors(np.array(out["T"]), np.array(out["T_gt"]))
    assert rre < 1.5 and rte < 0.6, (rre, rte)


@pytest.fixture(scope="module")
def lidar_pair():
    """A simulated HDL-32 pair (~31 k points each), 6 m and 120 deg apart."""
    from umereg.sim import simulate_pair

    src, tgt, T = simulate_pair(0, "hdl32", 6.0, 120.0, 3)
    return src[:, :3].astype(np.float64), tgt[:, :3].astype(np.float64), T


# One SEM method for both runs: ``auto`` takes the range image only for a scan in its own
# sensor frame, so a scan moved 10^6 m is equalised by MLS (tested below for accuracy).
UTM_KW = {"n_keypoints": 1000, "sem.method": "mls", "n_threads": 2}


@pytest.fixture(scope="module")
def utm_base(lidar_pair):
    import umereg

    src, tgt, _ = lidar_pair
    return umereg.register(src, tgt, **UTM_KW)


def _offset_difference(base, far, o: np.ndarray) -> tuple[float, float, float, float]:
    """(rotation, translation) differences of the refined and the coarse transforms of the
    offset run, moved back to the centred frame, from the centred run."""
    from umereg.geometry import translation_T

    out = []
    for a, b in ((base.T_target_source, far.T_target_source),
                 (base.T_target_source_coarse, far.T_target_source_coarse)):  # fmt: skip
        back = translation_T(-o) @ b @ translation_T(o)
        out += [float(np.abs(back[:3, :3] - a[:3, :3]).max()), float(np.abs(back[:3, 3] - a[:3, 3]).max())]
    return tuple(out)  # type: ignore[return-value]


def test_grid_aligned_utm_offset_gives_the_same_transform(lidar_pair, utm_base):
    """An offset of whole voxels (600 km, 4200 km, 300 m: multiples of every voxel size)
    changes nothing: no float32 and no precision loss anywhere on the way."""
    import umereg

    src, tgt, _ = lidar_pair
    o = np.array([600_000.0, -4_200_000.0, 300.0])
    far = umereg.register(src + o, tgt + o, **UTM_KW)
    dR, dt, dRc, dtc = _offset_difference(utm_base, far, o)
    assert dR < 1e-6 and dt < 1e-3 and dRc < 1e-6 and dtc < 1e-3, (dR, dt, dRc, dtc)


def test_utm_offset_gives_the_same_transform(lidar_pair, utm_base):
    """10^6 m added to both clouds. The answer must stay right; the exact-equality target
    (1e-6 in rotation, 1e-3 m in translation) is not met yet: the SEM voxel grid is anchored
    at the coordinate origin (``floor(p / rho)``), so 10^6 m (not a multiple of rho = 0.3 m)
    shifts the grid by 0.1 m and the SEM samples differ; the coarse winner and the ICP
    optimum move with them (docs/reliability.md)."""
    import umereg
    from umereg.metrics import registration_errors

    src, tgt, T_gt = lidar_pair
    o = np.array([1.0e6, 1.0e6, 0.0])
    far = umereg.register(src + o, tgt + o, **UTM_KW)
    assert_rigid(far.T_target_source)
    dR, dt, dRc, dtc = _offset_difference(utm_base, far, o)
    from umereg.geometry import translation_T

    back = translation_T(-o) @ far.T_target_source @ translation_T(o)
    for T in (utm_base.T_target_source, back):
        rre, rte = registration_errors(T, T_gt)
        assert rre < 1.0 and rte < 0.3, (rre, rte)
    assert dR < 0.01 and dt < 0.1, (dR, dt)  # the same answer to ICP precision
    # the realistic case: a scan exported in UTM, default SEM (``auto`` -> MLS, not the range image)
    auto = umereg.register(src + o, tgt + o, n_keypoints=1000)
    rre, rte = registration_errors(translation_T(-o) @ auto.T_target_source @ translation_T(o), T_gt)
    assert rre < 1.0 and rte < 0.3, (rre, rte)
    if not (dR < 1e-6 and dt < 1e-3):
        pytest.xfail(f"10^6 m offset: rotation differs by {dR:.1e}, translation by {dt * 1e3:.1f} mm "
                     f"(coarse {dRc:.1e}, {dtc:.2f} m): SEM grid anchored at the origin")  # fmt: skip


# ============================================================== 4. determinism

DET_KW = {"n_keypoints": 1000}  # the outdoor preset as shipped: auto SEM (range image), learned coloring


def _stage_difference(cfg_a, cfg_b, cloud) -> str:
    """The first per-cloud stage whose output differs between two configs (for messages)."""
    from umereg.pipeline import Registrar

    a, b = Registrar(cfg_a).prepare(cloud), Registrar(cfg_b).prepare(cloud)
    for stage, x, y in (("sem", a.points, b.points), ("coloring", a.features, b.features),
                        ("keypoints", a.keypoints, b.keypoints), ("descriptors", a.descriptors, b.descriptors),
                        ("projections", a.projections, b.projections)):  # fmt: skip
        if x.shape != y.shape or not np.array_equal(x, y):
            return f"{stage} differs (shapes {x.shape} / {y.shape})"
    return "every per-cloud stage is identical: the difference is in matching/estimation/selection/ICP"


def _assert_same(a, b, what: str, explain: Callable[[], str] | None = None) -> None:
    same_coarse = np.array_equal(a.T_target_source_coarse, b.T_target_source_coarse)
    close = np.abs(a.T_target_source - b.T_target_source).max() <= 1e-9
    if not (same_coarse and close):
        detail = explain() if explain is not None else ""
        pytest.fail(f"{what}: coarse equal {same_coarse}, refined max diff "
                    f"{np.abs(a.T_target_source - b.T_target_source).max():.2e}; {detail}")  # fmt: skip


@pytest.fixture(scope="module")
def det_results(lidar_pair):
    import umereg

    src, tgt, _ = lidar_pair
    return {n: umereg.register(src, tgt, n_threads=n, **DET_KW) for n in (1, 2)}


def test_same_result_at_one_and_two_threads(lidar_pair, det_results):
    from umereg.config import preset

    src = lidar_pair[0]
    cfg = preset("outdoor").with_overrides(**DET_KW)
    _assert_same(det_results[1], det_results[2], "n_threads 1 vs 2",
                 lambda: _stage_difference(cfg.with_overrides(n_threads=1), cfg.with_overrides(n_threads=2), src))


def test_one_registrar_from_several_threads(lidar_pair, det_results):
    from umereg.config import preset
    from umereg.pipeline import Registrar

    src, tgt, _ = lidar_pair
    reg = Registrar(preset("outdoor").with_overrides(n_threads=2, **DET_KW))
    results: list = [None] * 3
    errors: list = []

    def work(i):
        try:
            results[i] = reg.register(src, tgt)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(results))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    assert not errors, errors
    for i, r in enumerate(results):
        _assert_same(det_results[2], r, f"Registrar.register in thread {i} of 3")


def test_umereg_register_from_threads_with_different_thread_counts(lidar_pair, det_results):
    """Two concurrent calls, one with n_threads=1 and one with 2 (each sets the global
    numba / torch thread counts while it runs): each must give its sequential answer."""
    import umereg

    src, tgt, _ = lidar_pair
    results: dict = {}
    errors: list = []

    def work(n):
        try:
            results[n] = umereg.register(src, tgt, n_threads=n, **DET_KW)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(n,)) for n in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    assert not errors, errors
    for n in (1, 2):
        _assert_same(det_results[n], results[n], f"umereg.register(n_threads={n}) beside another call")


# ================================================================== main: figures


def main(argv: list[str] | None = None) -> int:
    import argparse
    import tempfile

    parser = argparse.ArgumentParser(description="print the reader-fuzzing figures (docs/reliability.md)")
    parser.add_argument("--cases", type=int, default=CASES)
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--classes", nargs="*", default=FORMAT_CLASSES)
    args = parser.parse_args(argv)
    worker = ReadWorker()
    total = Counter()
    bad = 0
    print(f"| class | cases | cloud | InputError | failures | hangs | slowest read (s) | seconds |")
    print("|---|---|---|---|---|---|---|---|")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for cls in args.classes:
                rep = fuzz_class(worker, cls, args.cases, args.seed, Path(tmp) / cls)
                total.update(rep.outcomes)
                bad += len(rep.failures)
                print(f"| {cls} | {rep.n} | {rep.outcomes['cloud']} | {rep.outcomes['error']} | {len(rep.failures)} | "
                      f"{rep.outcomes['hang']} | {rep.slowest:.2f} | {rep.seconds:.1f} |", flush=True)
                if rep.failures:
                    print(_describe(rep, 20), file=sys.stderr)
                if rep.stalls:
                    print(f"{cls}: stalls (timed out once, fine at once when retried): {rep.stalls}", file=sys.stderr)
                if rep.slow_cases:
                    print(f"{cls}: reads over 2 s: {rep.slow_cases[:10]}", file=sys.stderr)
    finally:
        worker.close()
    print(f"total: {sum(total.values())} cases, {dict(total)}, failures {bad}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())


# ====================================================== 5. interrupts

_INTERRUPT_SCRIPT = r"""
import sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
from umereg.benchmarks.methods import register_method
from umereg.benchmarks.runner import run_benchmark
from test_benchmarks import _toy_pairs, centroid_method

def slow_method(source, target, options):
    time.sleep(float(sys.argv[3]))
    return centroid_method(source, target, options)

register_method("slow-centroid", slow_method)
run_benchmark(_toy_pairs(4), "slow-centroid", sys.argv[2], progress=False, plots=False)
print("finished")
"""


def test_ctrl_c_during_bench_leaves_a_resumable_run(tmp_path):
    """SIGINT while `bench` is between pairs and inside one: the results file holds whole
    records only, and the rerun registers each remaining pair once."""
    import json
    import signal
    import subprocess
    import time

    script = tmp_path / "run.py"
    script.write_text(_INTERRUPT_SCRIPT)
    out = tmp_path / "run"
    tests_dir = str(Path(__file__).parent)
    # a child of a background job starts with SIGINT ignored (and Python then installs no
    # KeyboardInterrupt handler): give it the default disposition, as a terminal would
    proc = subprocess.Popen([sys.executable, str(script), tests_dir, str(out), "1.0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    results = out / "results.jsonl"
    deadline = time.time() + 60
    while time.time() < deadline and not (results.is_file() and results.read_text().count("\n") >= 1):
        time.sleep(0.05)
    time.sleep(0.3)  # now inside the next pair's (sleeping) registration
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "finished" not in err
    lines = results.read_text().splitlines()
    assert 1 <= len(lines) < 4
    first = [json.loads(x)["id"] for x in lines]  # every line is a whole record
    # resume: the remaining pairs once each, the finished ones not again
    done = subprocess.run([sys.executable, str(script), tests_dir, str(out), "0"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    ids = [json.loads(x)["id"] for x in results.read_text().splitlines()]
    assert sorted(ids) == ["toy0", "toy1", "toy2", "toy3"] and ids[: len(first)] == first
