"""Accuracy on a real KITTI pair from ../shared/data (skipped when it is absent).

Pair 15 -> 0 of sequence 00 is the farthest of the 21 (11.7 m) and frame 15 is never used
in training, so it checks the shipped network on data it has not seen; a 135 deg yaw is
applied to the source so the pair also needs the method's rotation invariance.
"""

from __future__ import annotations

import numpy as np
import pytest

import umereg
from umereg.datasets.kitti import read_pairs_table
from umereg.geometry import invert_T, make_T, rotation_z, transform_points
from umereg.io import read_points
from umereg.metrics import NORMAL_PRECISION, registration_errors


def _pair(root, src="000015", tgt="000000"):
    for seq, s, t, T in read_pairs_table(root / "pairs.txt"):
        if (s, t) == (src, tgt):
            velo = root / "sequences" / seq / "velodyne"
            return read_points(velo / f"{src}.bin"), read_points(velo / f"{tgt}.bin"), T
    pytest.skip(f"pair {src}->{tgt} not in {root / 'pairs.txt'}")


@pytest.mark.parametrize("coloring", ["auto", "geometric"])
def test_real_kitti_pair_with_large_yaw(shared_data, coloring):
    root = shared_data / "kitti"
    if not (root / "pairs.txt").is_file():
        pytest.skip("no KITTI pairs in the shared data")
    source, target, T_gt = _pair(root)
    R_yaw = make_T(rotation_z(135.0), np.zeros(3))
    result = umereg.register(transform_points(R_yaw, source), target, "outdoor", **{"coloring.kind": coloring})
    assert result.info["coloring"] == ("learned" if coloring == "auto" else "geometric")
    rre, rte = registration_errors(result.T_target_source, T_gt @ invert_T(R_yaw))
    assert rre <= NORMAL_PRECISION[0] and rte <= NORMAL_PRECISION[1], (rre, rte)
