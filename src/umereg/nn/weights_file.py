"""Read a weights file written by :func:`umereg.nn.save_weights` without importing torch.

``save_weights`` writes ``torch.save``'s zip format: ``<name>/data.pkl`` (a pickle of
``{"format", "version", "meta", "state_dict"}`` whose tensors refer to raw storages) and
one ``<name>/data/<key>`` member per storage (little-endian bytes). This reader unpickles
``data.pkl`` with an allow-list of the few globals such a file uses (tensor rebuild,
storage types, ``OrderedDict``) and maps every tensor onto a NumPy array, so the CLI and
the NumPy/numba forward pass (:mod:`umereg.nn.forward_numba`) need no torch at all.
Anything else in the pickle (a foreign or hostile file) is refused, as
``torch.load(weights_only=True)`` would.
"""

from __future__ import annotations

import collections
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

__all__ = ["WEIGHTS_FORMAT", "read_weights"]

WEIGHTS_FORMAT = "umereg-nn-weights"

_STORAGE_DTYPES = {
    "HalfStorage": np.float16,
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}


class _StorageType:
    def __init__(self, name: str):
        self.dtype = np.dtype(_STORAGE_DTYPES[name])


def _rebuild_tensor(storage, offset, size, stride, *_):
    arr = storage
    if len(size) == 0:
        return np.array(arr[offset])
    item = arr.itemsize
    return np.lib.stride_tricks.as_strided(
        arr[offset:], shape=tuple(size), strides=tuple(s * item for s in stride)
    ).copy()


class _Unpickler(pickle.Unpickler):
    def __init__(self, fh, zf: zipfile.ZipFile, prefix: str):
        super().__init__(fh)
        self._zf = zf
        self._prefix = prefix
        self._storages: dict[str, np.ndarray] = {}

    def find_class(self, module: str, name: str):
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        raise pickle.UnpicklingError(f"global {module}.{name} is not allowed in a weights file")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unsupported persistent id {pid!r}")
        storage_type, key, _location, numel = pid[1], str(pid[2]), pid[3], int(pid[4])
        if not isinstance(storage_type, _StorageType):
            raise pickle.UnpicklingError("unknown storage type")
        arr = self._storages.get(key)
        if arr is None:
            raw = self._zf.read(f"{self._prefix}data/{key}")
            arr = np.frombuffer(raw, dtype=storage_type.dtype.newbyteorder("<"))
            if arr.size < numel:
                raise pickle.UnpicklingError(f"storage {key} is truncated")
            self._storages[key] = arr = arr[:numel]
        return arr


def read_weights(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``(state_dict as NumPy arrays, meta)`` of a file written by ``save_weights``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"weights file {path} does not exist")
    try:
        with zipfile.ZipFile(path) as zf:
            pkl = [n for n in zf.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
            if len(pkl) != 1:
                raise InputError(f"{path} is not a umereg network weights file")
            prefix = pkl[0][: -len("data.pkl")]
            with zf.open(pkl[0]) as fh:
                payload = _Unpickler(fh, zf, prefix).load()
    except InputError:
        raise
    except (zipfile.BadZipFile, pickle.UnpicklingError, KeyError, EOFError, ValueError, TypeError) as e:
        raise InputError(f"cannot read weights file {path}: {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        raise InputError(f"{path} is not a umereg network weights file")
    sd = payload.get("state_dict")
    if not isinstance(sd, dict) or not all(isinstance(v, np.ndarray) for v in sd.values()):
        raise InputError(f"{path}: malformed state_dict")
    return dict(sd), dict(payload.get("meta") or {})
