"""Pose graphs: edges from registrations, the files that SLAM tools read, and optimisation.

Conventions (the same as the rest of umereg):

* Every transform is a 4x4 homogeneous float64 matrix, translations in metres.
* ``T_target_source`` maps points of the source frame into the target frame.
* A pose ``T_world_i`` maps points of frame ``i`` into the world frame.
* An :class:`Edge` between vertices ``i`` (target) and ``j`` (source) carries the
  measurement ``T_i_j = inv(T_world_i) @ T_world_j``: exactly the ``T_target_source`` a
  registration returns for target = scan ``i``, source = scan ``j``.
* Information matrices are 6x6 and ordered like g2o's ``EDGE_SE3:QUAT``: translation
  (x, y, z, in 1/m^2) first, then rotation (about x, y, z, in 1/rad^2).

g2o's ``EDGE_SE3:QUAT from to x y z qx qy qz qw I11 I12 ... I66`` stores the pose of
``to`` in the frame of ``from`` followed by the 21 upper-triangular entries of the
information matrix, row by row; so an :class:`Edge` is written with ``from = i`` and
``to = j``. The information matrix is written as it is, as GTSAM's ``readG2o`` /
``writeG2o`` do; strictly, g2o's own rotation error is the quaternion's vector part (about
half the angle), so g2o itself weighs rotations about 4x less than these radian-based
numbers say. Translation weights are unaffected.

Writers: :func:`write_g2o`, :func:`write_edges_csv`, :func:`write_kitti_poses`,
:func:`write_tum_poses`; readers for round trips and users: :func:`read_g2o`,
:func:`read_kitti_poses`, :func:`read_tum_poses`. :func:`optimize_pose_graph` needs the
optional ``gtsam`` package (``pip install 'umereg[graph]'``), imported only when called.

Every failure a user can cause (wrong shape, non-finite numbers, an edge to an unknown
vertex, a malformed line) raises :class:`umereg.errors.InputError` with a one-line message.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from umereg.datasets.kitti import read_kitti_poses  # noqa: F401 - re-exported beside write_kitti_poses
from umereg.errors import InputError

__all__ = [
    "EDGE_KINDS",
    "Edge",
    "information_from_quality",
    "odometry_edges",
    "optimize_pose_graph",
    "read_g2o",
    "read_kitti_poses",
    "read_tum_poses",
    "write_edges_csv",
    "write_g2o",
    "write_kitti_poses",
    "write_tum_poses",
]

EDGE_KINDS = ("odometry", "loop")

#: Tolerance on ``R.T @ R == I``, ``det R == 1`` and the last row ``[0, 0, 0, 1]``.
_RIGID_TOL = 1e-5
#: Lever arm (m) that converts a translation sigma into a rotation sigma.
_LEVER_M = 10.0
#: Translation sigma assumed when a registration reports no RMSE.
_DEFAULT_SIGMA_T = 0.1
#: Sigma (m and rad) of the priors that hold fixed vertices in place during optimisation.
_FIXED_SIGMA = 1e-6
#: Column names of :func:`write_edges_csv` that extra columns may not reuse.
_CSV_COLUMNS = ("i", "j", "kind", "x", "y", "z", "qx", "qy", "qz", "qw")
#: g2o ordering (translation, rotation) -> GTSAM Pose3 tangent ordering (rotation, translation).
_G2O_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


# --------------------------------------------------------------------------------------
# validation helpers


def _finite_matrix(x: Any, shape: tuple[int, int], what: str, name: str) -> np.ndarray:
    """``x`` as a float64 copy of ``shape`` with finite entries, or InputError."""
    try:
        M = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what}: not {name} of numbers ({exc})") from None
    if M.shape != shape:
        raise InputError(f"{what}: expected {name}, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise InputError(f"{what}: contains NaN or infinite values")
    return M


def _check_rigid(T: Any, what: str) -> np.ndarray:
    """``T`` as a (4,4) float64 copy, or InputError if it is not a finite rigid transform."""
    M = _finite_matrix(T, (4, 4), what, "a 4x4 matrix")
    if np.max(np.abs(M[3] - (0.0, 0.0, 0.0, 1.0))) > _RIGID_TOL:
        raise InputError(f"{what}: last row must be [0, 0, 0, 1], got {M[3].tolist()}")
    R = M[:3, :3]
    if np.max(np.abs(R.T @ R - np.eye(3))) > _RIGID_TOL or np.linalg.det(R) < 0.0:
        raise InputError(f"{what}: the 3x3 block is not a rotation matrix")
    M[3] = (0.0, 0.0, 0.0, 1.0)
    return M


def _check_poses(poses: Any, what: str = "poses") -> np.ndarray:
    """``poses`` as an (F,4,4) float64 array of rigid transforms, or InputError."""
    try:
        P = np.array(poses, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what}: not a numeric (F,4,4) array ({exc})") from None
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise InputError(f"{what}: expected an (F,4,4) array, got shape {P.shape}")
    for k in range(P.shape[0]):
        P[k] = _check_rigid(P[k], f"{what}[{k}]")
    return P


def _check_information(info: Any, what: str) -> np.ndarray:
    """``info`` as a (6,6) symmetric positive-definite float64 copy, or InputError."""
    M = _finite_matrix(info, (6, 6), what, "a 6x6 information matrix")
    scale = max(float(np.max(np.abs(M))), 1e-300)
    if np.max(np.abs(M - M.T)) > 1e-9 * scale:
        raise InputError(f"{what}: information matrix is not symmetric")
    M = 0.5 * (M + M.T)
    try:
        np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        raise InputError(f"{what}: information matrix is not positive definite") from None
    return M


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of rotation ``R``, with ``w >= 0``."""
    q = Rotation.from_matrix(R).as_quat()
    q = q / np.linalg.norm(q)
    if q[3] < 0.0:
        q = -q
    return q


def _pose_from_xyz_quat(values: Sequence[float], what: str) -> np.ndarray:
    """4x4 pose from ``x y z qx qy qz qw`` (the quaternion need not be unit)."""
    v = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise InputError(f"{what}: contains NaN or infinite values")
    q = v[3:7]
    n = float(np.linalg.norm(q))
    if n < 1e-12:
        raise InputError(f"{what}: quaternion has zero length")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / n).as_matrix()
    T[:3, 3] = v[:3]
    return T


def _num(x: float) -> str:
    """Shortest text that reads back as exactly the same float64."""
    return repr(float(x))


def _as_path(path: str | os.PathLike[str]) -> Path:
    return Path(os.fspath(path))


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot write file ({exc.strerror or exc})") from None


def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read file ({getattr(exc, 'strerror', None) or exc})") from None


def _floats(tokens: Sequence[str], where: str) -> list[float]:
    out = []
    for tok in tokens:
        try:
            out.append(float(tok))
        except ValueError:
            raise InputError(f"{where}: {tok!r} is not a number") from None
    return out


# --------------------------------------------------------------------------------------
# edges and information matrices


@dataclass
class Edge:
    """A relative-pose constraint between vertices ``i`` (target) and ``j`` (source).

    ``T_i_j`` is the 4x4 transform that maps frame-``j`` points into frame ``i``
    (``inv(T_world_i) @ T_world_j``, a registration's ``T_target_source``);
    ``information`` is its 6x6 information matrix (inverse covariance), ordered
    translation (1/m^2) then rotation (1/rad^2). ``kind`` is ``"odometry"`` or ``"loop"``;
    ``metadata`` holds free-form extras (``p_correct``, ``rmse_m``, ``verdict``, ...) that
    :func:`write_edges_csv` writes as columns. Construction validates and copies the
    arrays (InputError on a bad one).
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    kind: str = "loop"
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("i", "j"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise InputError(f"edge {self.i}->{self.j}: vertex {name} must be a non-negative integer, got {v!r}")
            setattr(self, name, int(v))
        if self.i == self.j:
            raise InputError(f"edge {self.i}->{self.j}: an edge must join two different vertices")
        if self.kind not in EDGE_KINDS:
            raise InputError(f"edge {self.i}->{self.j}: kind must be one of {EDGE_KINDS}, got {self.kind!r}")
        what = f"edge {self.i}->{self.j}"
        self.T_i_j = _check_rigid(self.T_i_j, what)
        self.information = _check_information(self.information, what)
        self.metadata = dict(self.metadata)


def _diagonal_information(sigma_t: float, sigma_r: float) -> np.ndarray:
    return np.diag([1.0 / sigma_t**2] * 3 + [1.0 / sigma_r**2] * 3)


def information_from_quality(
    rmse_m: float | None,
    p_correct: float | None,
    *,
    min_sigma_t: float = 0.02,
    min_sigma_r_rad: float = 0.002,
) -> np.ndarray:
    """6x6 diagonal information matrix of a registration edge from its quality numbers.

    The model, deliberately simple:

    * translation sigma ``s_t = max(rmse_m, min_sigma_t)`` (metres); ``rmse_m=None``
      (unknown) counts as 0.1 m;
    * rotation sigma ``s_r = max(s_t / 10 m, min_sigma_r_rad)`` (radians): a rotation error
      of ``s_r`` moves a point 10 m away by about ``s_t``;
    * information ``diag(1/s_t^2 x3, 1/s_r^2 x3)``, then multiplied by
      ``p = clip(p_correct, 1e-3, 1)`` (``None`` counts as 1): an edge that is probably
      wrong pulls the graph less.

    The result decreases (in every diagonal entry, weakly) as ``rmse_m`` grows and
    increases as ``p_correct`` grows.
    """
    if not (math.isfinite(min_sigma_t) and min_sigma_t > 0.0):
        raise InputError(f"min_sigma_t must be a positive number, got {min_sigma_t!r}")
    if not (math.isfinite(min_sigma_r_rad) and min_sigma_r_rad > 0.0):
        raise InputError(f"min_sigma_r_rad must be a positive number, got {min_sigma_r_rad!r}")
    if rmse_m is None:
        rmse = _DEFAULT_SIGMA_T
    else:
        rmse = float(rmse_m)
        if not (math.isfinite(rmse) and rmse >= 0.0):
            raise InputError(f"rmse_m must be a finite non-negative number, got {rmse_m!r}")
    if p_correct is None:
        p = 1.0
    else:
        p = float(p_correct)
        if not math.isfinite(p):
            raise InputError(f"p_correct must be a finite number, got {p_correct!r}")
    p = min(max(p, 1e-3), 1.0)
    sigma_t = max(rmse, min_sigma_t)
    sigma_r = max(sigma_t / _LEVER_M, min_sigma_r_rad)
    return _diagonal_information(sigma_t, sigma_r) * p


def odometry_edges(poses: np.ndarray, sigma_t: float = 0.05, sigma_r_deg: float = 0.5) -> list[Edge]:
    """Edges ``k -> k+1`` (kind ``"odometry"``) between consecutive poses.

    ``poses`` is (F,4,4) ``T_world_k``; each edge's measurement is
    ``inv(T_world_k) @ T_world_{k+1}`` and its information is diagonal with translation
    sigma ``sigma_t`` (m) and rotation sigma ``sigma_r_deg`` (degrees). F-1 edges (none
    for F < 2).
    """
    P = _check_poses(poses)
    if not (math.isfinite(sigma_t) and sigma_t > 0.0):
        raise InputError(f"sigma_t must be a positive number, got {sigma_t!r}")
    if not (math.isfinite(sigma_r_deg) and sigma_r_deg > 0.0):
        raise InputError(f"sigma_r_deg must be a positive number, got {sigma_r_deg!r}")
    info = _diagonal_information(sigma_t, math.radians(sigma_r_deg))
    return [
        Edge(k, k + 1, np.linalg.inv(P[k]) @ P[k + 1], info, kind="odometry")
        for k in range(P.shape[0] - 1)
    ]


def _check_edges(edges: Iterable[Edge], n_vertices: int | None, known: set[int] | None = None) -> list[Edge]:
    out = list(edges)
    for e in out:
        if not isinstance(e, Edge):
            raise InputError(f"edges must be umereg.posegraph.Edge objects, got {type(e).__name__}")
        for v in (e.i, e.j):
            if n_vertices is not None and not 0 <= v < n_vertices:
                raise InputError(f"edge {e.i}->{e.j}: vertex {v} is unknown (there are {n_vertices} poses, ids 0..{n_vertices - 1})")
            if known is not None and v not in known:
                raise InputError(f"edge {e.i}->{e.j}: vertex {v} is unknown (no pose has that id)")
    return out


# --------------------------------------------------------------------------------------
# g2o


def _pose_items(poses: np.ndarray | Mapping[int, np.ndarray]) -> list[tuple[int, np.ndarray]]:
    if isinstance(poses, Mapping):
        items = []
        for k, T in sorted(poses.items()):
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
                raise InputError(f"poses: vertex ids must be non-negative integers, got {k!r}")
            items.append((int(k), _check_rigid(T, f"poses[{k}]")))
        return items
    P = _check_poses(poses)
    return list(enumerate(P))


def write_g2o(
    path: str | os.PathLike[str],
    poses: np.ndarray | Mapping[int, np.ndarray] | None,
    edges: Iterable[Edge],
    fix_first: bool = True,
) -> None:
    """Write a pose graph in g2o's 3-D format (``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT``).

    ``poses``: (F,4,4) ``T_world_k`` for vertices ``0..F-1``, or a mapping id -> 4x4 (as
    :func:`read_g2o` returns), or ``None`` to write the edges only (no vertex lines and no
    ``FIX`` line: for a tool that brings its own initial guess). With poses, every edge
    must join two of them, and ``fix_first`` adds ``FIX <lowest id>``.

    Lines: ``VERTEX_SE3:QUAT id x y z qx qy qz qw``, then ``FIX id``, then
    ``EDGE_SE3:QUAT i j x y z qx qy qz qw`` + the 21 upper-triangular information entries
    (row-major; translation block first). Quaternions are unit, (x, y, z, w) with
    ``w >= 0``; every number is written at full float64 precision, so a write/read round
    trip is lossless up to the quaternion conversion (~1e-16).
    """
    p = _as_path(path)
    items = _pose_items(poses) if poses is not None else []
    edge_list = _check_edges(edges, None, {k for k, _ in items} if poses is not None else None)
    lines = []
    for k, T in items:
        q = _quat_xyzw(T[:3, :3])
        lines.append(" ".join(["VERTEX_SE3:QUAT", str(k), *map(_num, T[:3, 3]), *map(_num, q)]))
    if fix_first and items:
        lines.append(f"FIX {items[0][0]}")
    iu = np.triu_indices(6)
    for e in edge_list:
        q = _quat_xyzw(e.T_i_j[:3, :3])
        fields = ["EDGE_SE3:QUAT", str(e.i), str(e.j), *map(_num, e.T_i_j[:3, 3]), *map(_num, q)]
        fields += [_num(v) for v in e.information[iu]]
        lines.append(" ".join(fields))
    _write_text(p, "\n".join(lines) + ("\n" if lines else ""))


def read_g2o(path: str | os.PathLike[str]) -> tuple[dict[int, np.ndarray], list[Edge]]:
    """Read a g2o 3-D pose graph: ``({id: T_world_id}, [Edge, ...])``.

    Understands ``VERTEX_SE3:QUAT``, ``EDGE_SE3:QUAT`` and ``FIX`` (accepted, not
    returned); blank lines and ``#`` comments are skipped; quaternions are normalised.
    g2o stores no edge kind, so an edge ``k -> k+1`` is read as ``"odometry"`` and any
    other as ``"loop"``. A malformed line, another record type, a repeated vertex id, or
    (when the file has vertices) an edge to an unknown vertex raises InputError naming
    ``file:line``.
    """
    p = _as_path(path)
    poses: dict[int, np.ndarray] = {}
    edges: list[Edge] = []
    edge_lines: list[int] = []
    iu = np.triu_indices(6)

    def vertex_id(tok: str, where: str) -> int:
        try:
            v = int(tok)
        except ValueError:
            raise InputError(f"{where}: vertex id {tok!r} is not an integer") from None
        if v < 0:
            raise InputError(f"{where}: vertex id {v} is negative")
        return v

    for lineno, raw in enumerate(_read_lines(p), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{p}:{lineno}"
        tokens = line.split()
        tag = tokens[0]
        if tag == "VERTEX_SE3:QUAT":
            if len(tokens) != 9:
                raise InputError(f"{where}: VERTEX_SE3:QUAT needs 8 values (id x y z qx qy qz qw), got {len(tokens) - 1}")
            k = vertex_id(tokens[1], where)
            if k in poses:
                raise InputError(f"{where}: vertex {k} is defined twice")
            poses[k] = _pose_from_xyz_quat(_floats(tokens[2:], where), where)
        elif tag == "EDGE_SE3:QUAT":
            if len(tokens) != 31:
                raise InputError(
                    f"{where}: EDGE_SE3:QUAT needs 30 values (from to x y z qx qy qz qw + 21 information entries), got {len(tokens) - 1}"
                )
            i, j = vertex_id(tokens[1], where), vertex_id(tokens[2], where)
            values = _floats(tokens[3:], where)
            T = _pose_from_xyz_quat(values[:7], where)
            info = np.zeros((6, 6))
            info[iu] = values[7:]
            info = info + np.triu(info, 1).T
            try:
                edges.append(Edge(i, j, T, info, kind="odometry" if j == i + 1 else "loop"))
            except InputError as exc:
                raise InputError(f"{where}: {exc}") from None
            edge_lines.append(lineno)
        elif tag == "FIX":
            for tok in tokens[1:]:
                vertex_id(tok, where)
        else:
            raise InputError(f"{where}: unsupported record {tag!r} (only VERTEX_SE3:QUAT, EDGE_SE3:QUAT and FIX are read)")
    if poses:
        for e, lineno in zip(edges, edge_lines):
            for v in (e.i, e.j):
                if v not in poses:
                    raise InputError(f"{p}:{lineno}: edge {e.i}->{e.j}: vertex {v} is unknown (no VERTEX_SE3:QUAT line defines it)")
    return poses, edges


# --------------------------------------------------------------------------------------
# CSV of edges


def write_edges_csv(
    path: str | os.PathLike[str],
    edges: Iterable[Edge],
    extra_columns: Sequence[Mapping[str, Any]] | None = None,
) -> None:
    """Write one CSV row per edge: ``i,j,kind,x,y,z,qx,qy,qz,qw`` then extra columns.

    ``x..qw`` are the translation and unit quaternion (w >= 0) of ``T_i_j``. Extra columns
    come from each edge's ``metadata`` and, when given, from ``extra_columns`` (one mapping
    per edge, same order; its values win over the metadata's): the union of their keys, in
    first-seen order; a row missing a key gets an empty cell. Floats are written at full
    precision.
    """
    p = _as_path(path)
    edge_list = _check_edges(edges, None)
    if extra_columns is None:
        extras: list[Mapping[str, Any]] = [{} for _ in edge_list]
    else:
        extras = list(extra_columns)
        if len(extras) != len(edge_list):
            raise InputError(f"extra_columns has {len(extras)} rows for {len(edge_list)} edges")
    rows_extra: list[dict[str, Any]] = []
    names: dict[str, None] = {}
    for e, x in zip(edge_list, extras):
        if not isinstance(x, Mapping):
            raise InputError(f"extra_columns rows must be mappings, got {type(x).__name__}")
        merged = {**e.metadata, **x}
        for key in merged:
            if not isinstance(key, str):
                raise InputError(f"extra column names must be strings, got {key!r}")
            if key in _CSV_COLUMNS:
                raise InputError(f"extra column {key!r} clashes with a standard column")
            names.setdefault(key)
        rows_extra.append(merged)

    def cell(v: Any) -> Any:
        if v is None:
            return ""
        if isinstance(v, (float, np.floating)):
            return _num(v)
        if isinstance(v, np.integer):
            return int(v)
        return v

    try:
        with open(p, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow([*_CSV_COLUMNS, *names])
            for e, merged in zip(edge_list, rows_extra):
                q = _quat_xyzw(e.T_i_j[:3, :3])
                w.writerow(
                    [e.i, e.j, e.kind, *map(_num, e.T_i_j[:3, 3]), *map(_num, q)]
                    + [cell(merged.get(k)) for k in names]
                )
    except OSError as exc:
        raise InputError(f"{p}: cannot write file ({exc.strerror or exc})") from None


# --------------------------------------------------------------------------------------
# trajectories: KITTI and TUM


def write_kitti_poses(path: str | os.PathLike[str], poses: np.ndarray) -> None:
    """Write a trajectory in the KITTI odometry format: per pose one line of the 12 numbers
    of its top 3x4 block, row-major, space-separated, at full float64 precision."""
    P = _check_poses(poses)
    lines = [" ".join(_num(v) for v in T[:3].ravel()) for T in P]
    _write_text(_as_path(path), "".join(line + "\n" for line in lines))


def write_tum_poses(
    path: str | os.PathLike[str],
    poses: np.ndarray,
    timestamps: Sequence[float] | np.ndarray | None = None,
) -> None:
    """Write a trajectory in the TUM RGB-D format: per pose ``t x y z qx qy qz qw``.

    ``timestamps`` (seconds, one per pose) default to the frame index (0.0, 1.0, ...).
    The quaternion is unit with ``w >= 0``; numbers are written at full precision.
    """
    P = _check_poses(poses)
    if timestamps is None:
        t = np.arange(P.shape[0], dtype=np.float64)
    else:
        try:
            t = np.asarray(timestamps, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"timestamps: not numeric ({exc})") from None
        if t.shape != (P.shape[0],):
            raise InputError(f"timestamps: expected {P.shape[0]} values (one per pose), got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise InputError("timestamps: contain NaN or infinite values")
    lines = []
    for tk, T in zip(t, P):
        q = _quat_xyzw(T[:3, :3])
        lines.append(" ".join([_num(tk), *map(_num, T[:3, 3]), *map(_num, q)]))
    _write_text(_as_path(path), "".join(line + "\n" for line in lines))


def read_tum_poses(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: ``(timestamps (F,), poses (F,4,4))``; ``#`` comments skipped."""
    p = _as_path(path)
    times, poses = [], []
    for lineno, raw in enumerate(_read_lines(p), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{p}:{lineno}"
        values = _floats(line.replace(",", " ").split(), where)
        if len(values) != 8:
            raise InputError(f"{where}: a TUM pose line needs 8 numbers (t x y z qx qy qz qw), got {len(values)}")
        if not math.isfinite(values[0]):
            raise InputError(f"{where}: timestamp is not finite")
        times.append(values[0])
        poses.append(_pose_from_xyz_quat(values[1:], where))
    return np.array(times, dtype=np.float64), np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


# --------------------------------------------------------------------------------------
# optimisation


def _components(n: int, edges: Sequence[Edge]) -> list[int]:
    """Union-find root of each of ``n`` vertices."""
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for e in edges:
        ri, rj = find(e.i), find(e.j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    return [find(a) for a in range(n)]


def optimize_pose_graph(
    poses: np.ndarray,
    edges: Iterable[Edge],
    fixed: Iterable[int] = (0,),
    max_iterations: int = 100,
) -> np.ndarray:
    """Optimise a pose graph; returns the optimised (F,4,4) ``T_world_k``.

    ``poses`` (F,4,4) is the initial guess (e.g. chained odometry); each :class:`Edge`
    ``i -> j`` adds the factor ``T_i_j ~ inv(T_world_i) @ T_world_j`` weighted by its
    information. Vertices in ``fixed`` are held at their initial pose (returned exactly
    as given). A connected group of vertices with no fixed vertex has its lowest id held
    instead (otherwise its placement would be arbitrary); a vertex that no edge touches is
    returned unchanged. Solved with GTSAM's Levenberg-Marquardt (``Pose3``,
    ``BetweenFactorPose3``, priors on the fixed vertices), at most ``max_iterations``
    iterations. Needs ``gtsam`` (``pip install 'umereg[graph]'``); InputError when it is
    missing.
    """
    P = _check_poses(poses)
    n = P.shape[0]
    edge_list = _check_edges(edges, n)
    fixed_ids: list[int] = []
    for k in fixed:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < n:
            raise InputError(f"fixed: vertex {k!r} is unknown (there are {n} poses, ids 0..{n - 1})")
        fixed_ids.append(int(k))
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
        raise InputError(f"max_iterations must be a positive integer, got {max_iterations!r}")
    if not edge_list:
        return P
    try:
        import gtsam
    except ImportError:
        raise InputError("pose-graph optimisation needs gtsam: pip install 'umereg[graph]'") from None

    # Gauge: every connected component gets at least one held vertex.
    roots = _components(n, edge_list)
    held = set(fixed_ids)
    held_roots = {roots[k] for k in held}
    used_set = {v for e in edge_list for v in (e.i, e.j)}
    used = sorted(used_set)
    for v in used:  # ascending, so the first vertex met in a component is its lowest id
        if roots[v] not in held_roots:
            held.add(v)
            held_roots.add(roots[v])

    def pose3(T: np.ndarray) -> Any:
        R = Rotation.from_matrix(T[:3, :3]).as_matrix()  # exactly orthonormal for gtsam
        return gtsam.Pose3(gtsam.Rot3(R), np.ascontiguousarray(T[:3, 3]))

    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    for v in used:
        initial.insert(v, pose3(P[v]))
    prior_noise = gtsam.noiseModel.Isotropic.Sigma(6, _FIXED_SIGMA)
    for v in sorted(held & used_set):
        graph.add(gtsam.PriorFactorPose3(v, pose3(P[v]), prior_noise))
    for e in edge_list:
        info = np.ascontiguousarray(e.information[np.ix_(_G2O_TO_GTSAM, _G2O_TO_GTSAM)])
        noise = gtsam.noiseModel.Gaussian.Information(info)
        graph.add(gtsam.BetweenFactorPose3(e.i, e.j, pose3(e.T_i_j), noise))

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(max_iterations))
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    try:
        result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    except RuntimeError as exc:
        raise InputError(f"pose-graph optimisation failed: {exc}") from None

    out = P.copy()
    for v in used:
        if v not in fixed_ids:
            out[v] = np.asarray(result.atPose3(v).matrix(), dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise InputError("pose-graph optimisation diverged (non-finite poses)")
    return out
