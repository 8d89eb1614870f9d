"""Metrics against hand-computed values."""

import numpy as np
import pytest

from umereg.geometry import make_T, rotation_z
from umereg.metrics import cre, registration_errors, registration_recall, rmse_under, rre_deg, rte


def test_rre_rte_hand_values():
    assert rre_deg(rotation_z(30), rotation_z(0)) == pytest.approx(30.0)
    assert rre_deg(rotation_z(170), rotation_z(-170)) == pytest.approx(20.0)
    assert rre_deg(rotation_z(180), np.eye(3)) == pytest.approx(180.0)
    assert rte(np.array([3.0, 4.0, 0.0]), np.zeros(3)) == pytest.approx(5.0)
    r, t = registration_errors(make_T(rotation_z(2), [1, 0, 0]), make_T(np.eye(3), [0, 0, 0]))
    assert r == pytest.approx(2.0) and t == pytest.approx(1.0)


def test_registration_recall_counts_failures_and_nan():
    rre = np.array([0.5, 1.4, 1.6, 0.1, np.nan])
    rte_m = np.array([0.1, 0.59, 0.1, 0.7, 0.0])
    assert registration_recall(rre, rte_m, 1.5, 0.6) == pytest.approx(2 / 5)
    assert registration_recall(rre, rte_m, 5.0, 2.0) == pytest.approx(4 / 5)


def test_cre_hand_values():
    # pure translation error d: every vertex moves by d
    assert cre(make_T(np.eye(3), [0.3, 0, 0.4]), np.eye(4)) == pytest.approx(0.5)
    # pure 180 deg yaw error on the unit cube: vertex (x, y, z) -> (-x, -y, z), error 2 sqrt(x^2 + y^2)
    assert cre(make_T(rotation_z(180), [0, 0, 0]), np.eye(4)) == pytest.approx(2 * np.sqrt(0.5))
    # cube of +-30 m (the L_reg cube): scales the rotational part
    assert cre(make_T(rotation_z(180), [0, 0, 0]), np.eye(4), half_side=30) == pytest.approx(2 * np.sqrt(1800))


def test_rmse_under():
    src = np.array([[0.0, 0, 0], [1, 0, 0]])
    tgt = src + [0.0, 0.0, 0.1]
    assert rmse_under(make_T(np.eye(3), [0, 0, 0.1]), src, tgt) == pytest.approx(0.0)
    assert rmse_under(np.eye(4), src, tgt) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        rmse_under(np.eye(4), src, tgt[:1])


def test_rmse_against_truth_is_the_rmse_of_the_source_under_both_transforms():
    from umereg.geometry import make_T
    from umereg.metrics import rmse_against_truth

    pts = np.random.default_rng(0).uniform(-1, 1, (30_000, 3))
    shift = make_T(np.eye(3), np.array([0.3, 0.0, 0.4]))
    assert rmse_against_truth(shift, np.eye(4), pts) == pytest.approx(0.5)  # on a 20 000-point subsample
    assert rmse_against_truth(np.eye(4), np.eye(4), pts[:10]) == 0.0
    assert rmse_against_truth(shift, np.eye(4), pts[:0]) is None
