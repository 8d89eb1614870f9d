"""The ``object`` preset on the real Stanford bunny scans (bun045 -> bun000, 45 deg apart),
as given and under large random rotations of the source (issue: indoor / objects)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import umereg
from umereg.io import read_points
from umereg.metrics import registration_errors


@pytest.mark.parametrize("seed", [None, 1, 5, 7])  # 7: 154 deg, 5: 168 deg
def test_bunny_object_preset_under_large_rotations(shared_data, seed):
    from scipy.spatial.transform import Rotation

    root = shared_data / "bunny"
    tok = next(ln.split() for ln in (root / "pairs.txt").read_text().splitlines() if not ln.startswith("#"))
    T = np.array(tok[2:18], dtype=np.float64).reshape(4, 4)
    src, tgt = read_points(root / tok[0]), read_points(root / tok[1])
    R = np.eye(4)
    if seed is not None:
        R[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no learned weights ship for objects: geometric coloring
        res = umereg.register(src @ R[:3, :3].T, tgt, preset="object")
    rre, rte = registration_errors(res.T_target_source, T @ np.linalg.inv(R))
    # a 15 cm object: 3 deg and 5 mm (the list's own ground truth is good to about 1 deg)
    assert rre <= 3.0 and rte <= 0.005, (rre, rte)
