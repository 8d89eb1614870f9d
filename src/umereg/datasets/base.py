"""The pair protocol every loader implements: ``Pair`` and ``PairDataset``.

A ``Pair`` is one registration problem: a source cloud, a target cloud and the ground
truth ``T_target_source`` (4x4, maps source points into the target frame,
x_target = R x_source + t). Clouds are either (N, 3) float64 arrays or lazy loaders
(zero-argument callables returning one), so a dataset of thousands of pairs costs nothing
until a pair is used, and pairs pickle cheaply to worker processes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol, Sequence, Union, runtime_checkable

import numpy as np

from umereg.errors import InputError
from umereg.geometry import rotation_angle_deg, transform_points

Cloud = Union[np.ndarray, Callable[[], np.ndarray]]


# --------------------------------------------------------------------------- reading


def read_points_file(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a scan file.

    Every format of ``umereg.io`` (KITTI ``.bin``, nuScenes ``.pcd.bin``, PLY, PCD, ...)
    is read by ``umereg.io.read_points`` with its corrupt-file checks; GeoTransformer's
    3DMatch ``.pth`` fragments (a torch-saved numpy array) are read with ``torch.load``.
    """
    from umereg.io import read_points

    path = Path(path)
    if not path.is_file():
        raise InputError(f"scan file {path} does not exist")
    if path.name.lower().endswith(".pth"):
        return _as_points(_load_pth(path), path)
    return np.asarray(read_points(path), dtype=np.float64)


def read_pair_pickle(path: Path) -> Any:
    """The entries of a benchmark pair pickle (FCGF / GeoTransformer), or a clear InputError."""
    import pickle

    try:
        with open(path, "rb") as fh:
            return pickle.load(fh)  # noqa: S301 - a benchmark list the user pointed us at
    except (OSError, pickle.UnpicklingError, EOFError) as exc:
        raise InputError(f"cannot read the pair pickle {path}: {exc}") from None


def _as_points(arr: Any, path: Path) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise InputError(f"{path}: expected an (N, >=3) array of points, got shape {arr.shape}")
    return np.ascontiguousarray(arr[:, :3], dtype=np.float64)


def _load_pth(path: Path) -> np.ndarray:
    from umereg.errors import require_torch

    torch = require_torch(f"reading {path.name} (a torch .pth file)")

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        # GeoTransformer saves plain numpy arrays, which the safe unpickler refuses; allow
        # exactly the numpy reconstruction helpers.
        allowed = [np.ndarray, np.dtype]
        try:
            from numpy._core.multiarray import _reconstruct  # numpy >= 2
        except ImportError:  # pragma: no cover
            from numpy.core.multiarray import _reconstruct  # type: ignore[no-redef]
        allowed.append(_reconstruct)
        allowed.extend({type(np.dtype(t)) for t in ("float32", "float64")})
        try:
            with torch.serialization.safe_globals(allowed):
                obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise InputError(f"cannot read {path} as a saved array of points: {exc}") from None
    if isinstance(obj, dict):
        for key in ("points", "pcd", "xyz", "coords"):
            if key in obj:
                obj = obj[key]
                break
    if hasattr(obj, "numpy"):
        obj = obj.numpy()
    return np.asarray(obj)


@dataclass(frozen=True)
class PointsFile:
    """Lazy loader of one scan file; optionally applies a 4x4 transform after reading.

    ``transform`` is used by augmented benchmark pairs (an extra rotation of the source
    about its sensor's z axis); the pair's ground truth already accounts for it.
    """

    path: str
    transform: tuple[tuple[float, ...], ...] | None = None

    def __call__(self) -> np.ndarray:
        pts = read_points_file(self.path)
        if self.transform is not None:
            pts = transform_points(np.asarray(self.transform, dtype=np.float64), pts)
        return pts

    @staticmethod
    def of(path: str | Path, transform: np.ndarray | None = None) -> "PointsFile":
        t = None if transform is None else tuple(tuple(float(v) for v in row) for row in np.asarray(transform))
        return PointsFile(str(path), t)


# --------------------------------------------------------------------------- pair


def _load(cloud: Cloud) -> np.ndarray:
    pts = cloud() if callable(cloud) else cloud
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"a cloud must be (N, 3), got shape {pts.shape}")
    return pts


@dataclass
class Pair:
    """One registration problem.

    ``metadata`` holds at least ``id`` (unique within its dataset); loaders add what they
    know: ``sequence``, ``source_frame``, ``target_frame``, ``distance_m`` (||t||),
    ``rotation_deg`` (single-angle magnitude of R), ``overlap``, ``scene``, ...
    """

    source: Cloud
    target: Cloud
    T_target_source: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        T = np.asarray(self.T_target_source, dtype=np.float64)
        if T.shape == (3, 4):
            T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
        if T.shape != (4, 4):
            raise InputError(f"T_target_source must be 4x4, got shape {T.shape}")
        self.T_target_source = T
        self.metadata = dict(self.metadata)
        self.metadata.setdefault("distance_m", float(np.linalg.norm(T[:3, 3])))
        self.metadata.setdefault("rotation_deg", float(rotation_angle_deg(T[:3, :3])))

    @property
    def id(self) -> str:
        return str(self.metadata.get("id", ""))

    def load_source(self) -> np.ndarray:
        return _load(self.source)

    def load_target(self) -> np.ndarray:
        return _load(self.target)

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        """``(source (N, 3), target (M, 3))`` as float64 arrays."""
        return self.load_source(), self.load_target()


@runtime_checkable
class PairDataset(Protocol):
    """What the runner needs of a dataset: a name, a length, indexing and iteration."""

    name: str

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Pair: ...

    def __iter__(self) -> Iterator[Pair]: ...


class PairList:
    """A list-backed ``PairDataset`` (what every loader returns).

    Ids are made unique: a repeated id gets ``#2``, ``#3``, ... appended.
    """

    def __init__(self, name: str, pairs: Sequence[Pair], info: dict[str, Any] | None = None):
        self.name = name
        self.pairs = list(pairs)
        self.info = dict(info or {})
        seen: dict[str, int] = {}
        for k, p in enumerate(self.pairs):
            pid = p.id or f"{k:06d}"
            if pid in seen:
                seen[pid] += 1
                pid = f"{pid}#{seen[pid]}"
            else:
                seen[pid] = 1
            p.metadata["id"] = pid
            p.metadata.setdefault("index", k)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> Pair:
        return self.pairs[index]

    def __iter__(self) -> Iterator[Pair]:
        return iter(self.pairs)

    def head(self, n: int | None) -> "PairList":
        """The first ``n`` pairs (all when ``n`` is None)."""
        if n is None:
            return self
        return PairList(self.name, self.pairs[: max(0, int(n))], self.info)

    def __repr__(self) -> str:
        return f"PairList({self.name!r}, {len(self)} pairs)"
