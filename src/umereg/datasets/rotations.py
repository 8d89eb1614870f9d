"""Benchmark pairs with their source turned by random rotations (``umereg bench --rotations N``).

``with_source_rotations(pairs, n)`` keeps every pair as given and adds ``n`` copies whose
source cloud is turned about its own frame's origin by a rotation Q drawn uniformly from
SO(3) (or about a random axis by a fixed angle, ``angle_deg``). The ground truth absorbs
it: a point x of the original source is Q x in the turned one, so
``T_target_source' = T_target_source @ [Q^T 0; 0 1]`` (same translation, rotation R Q^T).

Each rotation comes from its own generator seeded by the pair's id, the trial and
``seed``, so a subset (``--every``, ``--limit``), a resumed run or another machine turns
every pair the same way. Clouds stay lazy: a file-backed source becomes a ``PointsFile``
with the rotation composed into its transform, an array source is turned when loaded.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from umereg.datasets.base import Cloud, Pair, PairList, PointsFile, _load
from umereg.errors import InputError
from umereg.geometry import make_T, random_rotation, rotation_angle_deg, transform_points


@dataclass(frozen=True)
class RotatedCloud:
    """Lazy ``Q @ x`` of a cloud (an array or a zero-argument loader); picklable."""

    cloud: Any
    Q: tuple[tuple[float, ...], ...]

    def __call__(self) -> np.ndarray:
        return transform_points(make_T(np.asarray(self.Q), np.zeros(3)), _load(self.cloud))


def _turned(cloud: Cloud, Q: np.ndarray) -> Cloud:
    T_q = make_T(Q, np.zeros(3))
    if isinstance(cloud, PointsFile):  # compose into the file's own transform: stays one lazy read
        T_file = np.eye(4) if cloud.transform is None else np.asarray(cloud.transform, dtype=np.float64)
        return PointsFile.of(cloud.path, T_q @ T_file)
    return RotatedCloud(cloud, tuple(tuple(float(v) for v in row) for row in Q))


def trial_rotation(pair_id: str, trial: int, seed: int = 0, angle_deg: float | None = None) -> np.ndarray:
    """The rotation of ``trial`` (>= 1) of the pair ``pair_id``: uniform on SO(3), or about
    a random axis by ``angle_deg``; the same for the same arguments on every machine."""
    rng = np.random.default_rng([zlib.crc32(pair_id.encode()), int(trial), int(seed), 0x50C3])
    return random_rotation(rng, angle_deg)


def with_source_rotations(pairs: PairList, n: int, seed: int = 0, angle_deg: float | None = None) -> PairList:
    """Every pair as given, then ``n`` copies with a randomly turned source (module docstring).

    Ids: ``<id>`` as given, ``<id>/rot<k>`` for trial k = 1..n; the metadata gains
    ``rotation_trial`` (0 as given) and ``source_rotation_deg`` (the angle of Q).
    """
    n = int(n)
    if n < 0:
        raise InputError(f"--rotations must be >= 0, got {n}")
    if angle_deg is not None and not 0.0 < float(angle_deg) <= 180.0:
        raise InputError(f"the rotation angle must be in (0, 180] degrees, got {angle_deg}")
    if n == 0:
        return pairs
    out: list[Pair] = []
    for pair in pairs:
        base = {key: v for key, v in pair.metadata.items() if key != "index"}  # PairList renumbers
        out.append(Pair(pair.source, pair.target, pair.T_target_source,
                        {**base, "rotation_trial": 0, "source_rotation_deg": 0.0}))
        for k in range(1, n + 1):
            Q = trial_rotation(pair.id, k, seed, angle_deg)
            T = pair.T_target_source @ make_T(Q.T, np.zeros(3))  # same translation, rotation R Q^T
            md = {key: v for key, v in base.items() if key != "rotation_deg"}  # recomputed from T
            md.update(id=f"{pair.id}/rot{k}", rotation_trial=k, source_rotation_deg=float(rotation_angle_deg(Q)))
            out.append(Pair(_turned(pair.source, Q), pair.target, T, md))
    info = dict(pairs.info, rotations={"n": n, "seed": int(seed), "angle_deg": angle_deg,
                                       "about": "the source frame's origin"})
    return PairList(f"{pairs.name}+rot{n}", out, info)
