"""umereg.interior: points an answer puts inside the other cloud's hull but on nothing."""

import numpy as np
import pytest

from umereg.geometry import make_T, rotation_z
from umereg.interior import interior_shares, prepare_interior


def _room(rng, n=40_000):
    """A 6 x 3 m room seen from inside: floor, four walls, a 1 x 1 x 0.8 m table in one corner."""
    face = rng.integers(0, 6, n)
    u, v = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    x, y, z = u * 6.0, v * 3.0, np.zeros(n)
    pts = np.c_[x, y, z]
    pts[face == 1] = np.c_[np.zeros(n), v * 3.0, u * 2.5][face == 1]
    pts[face == 2] = np.c_[np.full(n, 6.0), v * 3.0, u * 2.5][face == 2]
    pts[face == 3] = np.c_[u * 6.0, np.zeros(n), v * 2.5][face == 3]
    pts[face == 4] = np.c_[u * 6.0, np.full(n, 3.0), v * 2.5][face == 4]
    pts[face == 5] = np.c_[0.5 + u, 0.5 + v, np.full(n, 0.8)][face == 5]  # the table top
    return pts


def test_the_right_answer_explains_the_interior_and_a_turned_room_does_not():
    rng = np.random.default_rng(0)
    target = prepare_interior(_room(rng), 0.05)
    source = prepare_interior(_room(rng), 0.05)  # another sampling of the same room
    right = interior_shares(source, target, np.eye(4), 0.075)
    assert max(right) < 0.01, right
    # turned 180 deg about the room's centre: walls land on walls, the table in the open
    c = np.array([3.0, 1.5, 0.0])
    turned = make_T(np.eye(3), c) @ make_T(rotation_z(np.pi), np.zeros(3)) @ make_T(np.eye(3), -c)
    wrong = interior_shares(source, target, turned, 0.075)
    assert min(wrong) > 0.1, (right, wrong)
    # slid 1 m along the room: the far wall crosses the interior
    slid = interior_shares(source, target, make_T(np.eye(3), [1.0, 0.0, 0.0]), 0.075)
    assert max(slid) > 0.1, slid


def test_points_outside_the_hull_do_not_count_and_flat_clouds_have_no_interior():
    rng = np.random.default_rng(1)
    room = prepare_interior(_room(rng), 0.05)
    # moved 20 m away: nothing inside either hull, nothing unexplained
    assert interior_shares(room, room, make_T(np.eye(3), [20.0, 0.0, 0.0]), 0.075) == (0.0, 0.0)
    flat = prepare_interior(np.c_[rng.uniform(0, 2, (2000, 2)), np.zeros(2000)], 0.05)
    assert flat.planes is None and not flat.inside(np.zeros((3, 3))).any()
    assert interior_shares(room, flat, np.eye(4), 0.075)[0] == 0.0
    inside = room.inside(np.array([[3.0, 1.5, 1.0], [30.0, 1.5, 1.0]]))
    assert inside.tolist() == [True, False]


def test_bad_input_is_refused():
    rng = np.random.default_rng(2)
    room = prepare_interior(_room(rng, 5000), 0.05)
    with pytest.raises(ValueError, match="4x4"):
        interior_shares(room, room, np.eye(3), 0.075)
    with pytest.raises(ValueError, match="finite"):
        interior_shares(room, room, np.full((4, 4), np.nan), 0.075)
    with pytest.raises(ValueError, match="distance"):
        interior_shares(room, room, np.eye(4), 0.0)
