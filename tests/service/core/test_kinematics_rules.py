"""kinematic_violation term by term, on trajectories whose exact violation follows from the definitions in
``mp_rbfn/service/core/kinematics.py`` (constant jerk, constant acceleration, one-step jumps)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mp_rbfn.kernel.contract import DT_S
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.core.kinematics import KINEMATIC_TOLERANCE, TERMS, kinematic_violation, violation_terms

T = DT_S * np.arange(31)


def trajectory(v: np.ndarray, delta: np.ndarray | float = 0.0) -> np.ndarray:
    """[1, 31, 5] with the given speed and steering profiles (x, y, theta play no part)."""
    out = np.zeros((1, len(v), 5), np.float32)
    out[0, :, 0] = np.concatenate([[0.0], np.cumsum(v[:-1]) * DT_S])
    out[0, :, 2] = v
    out[0, :, 3] = delta
    return out


def test_the_tolerance_and_terms() -> None:
    assert KINEMATIC_TOLERANCE == 0.05
    assert TERMS == ("steering", "speed", "steering_rate", "jerk", "braking", "gg_ellipse")


def test_constant_jerk_is_measured_exactly() -> None:
    # v = 15 + j t^2 / 2: second differences dt^2 j, so the jerk term is |j| / 10 - 1
    for j, want in [(5.0, 0.0), (10.0, 0.0), (15.0, 0.5), (-20.0, 1.0)]:
        v = 15.0 + 0.5 * j * T**2
        terms = violation_terms(trajectory(v), vehicle=PAPER)
        assert terms["jerk"][0] == pytest.approx(want, abs=2e-3), j


def test_braking_below_a_min() -> None:
    v = 28.0 - 23.0 * np.minimum(T, 1.0)  # a = -23 m/s^2 (twice a_min) for 1 s, then cruising at 5 m/s
    assert violation_terms(trajectory(v), vehicle=PAPER)["braking"][0] == pytest.approx(1.0, rel=1e-4)
    v = 28.0 - 11.5 * np.minimum(T, 1.0)
    assert violation_terms(trajectory(v), vehicle=PAPER)["braking"][0] == pytest.approx(0.0, abs=1e-5)


def test_speed_below_v_min_and_above_v_max() -> None:
    v = np.full(31, 5.0)
    v[7] = -2.8
    assert violation_terms(trajectory(v), vehicle=PAPER)["speed"][0] == pytest.approx(0.1, rel=1e-4)
    v[7] = 5.0
    v[9] = 30.8
    assert violation_terms(trajectory(v), vehicle=PAPER)["speed"][0] == pytest.approx(0.1, rel=1e-4)
    assert violation_terms(trajectory(np.full(31, 28.0)), vehicle=PAPER)["speed"][0] == 0.0
    assert violation_terms(trajectory(np.zeros(31)), vehicle=PAPER)["speed"][0] == 0.0


def test_steering_and_its_rate_of_either_sign() -> None:
    delta = np.zeros(31)
    delta[20:] = -1.1
    terms = violation_terms(trajectory(np.full(31, 0.0), delta), vehicle=PAPER)
    assert terms["steering"][0] == pytest.approx(0.1, rel=1e-4)
    assert terms["steering_rate"][0] == pytest.approx(1.1 / DT_S / 0.4 - 1, rel=1e-4)
    ramp = -0.04 * np.arange(31) * DT_S * 10  # -0.4 rad/s exactly
    assert violation_terms(trajectory(np.zeros(31), ramp), vehicle=PAPER)["steering_rate"][0] == pytest.approx(
        0.0, abs=1e-5
    )


def test_the_g_g_ellipse_braking_and_past_the_tangent_pole() -> None:
    # constant a = -23: at each node the a nearest 0 within dt j_max / 2 = 0.5 of the means, -22.5; braking is
    # judged against a_max (no power limit): sqrt((22.5 / 11.5)^2) - 1
    got = violation_terms(trajectory(28.0 - 23.0 * np.minimum(T, 1.0)), vehicle=PAPER)["gg_ellipse"][0]
    assert got == pytest.approx(22.5 / 11.5 - 1, rel=1e-4)
    # steering -2 rad (beyond the tangent's pole) is clamped to -1.5 rad: huge lateral acceleration, not tan(-2)
    assert violation_terms(trajectory(np.full(31, 10.0), -2.0), vehicle=PAPER)["gg_ellipse"][0] == pytest.approx(
        100 * np.tan(1.5) / 2.6 / 4.9 - 1, rel=1e-4
    )
    assert violation_terms(trajectory(np.full(31, 10.0), 2.0), vehicle=PAPER)["gg_ellipse"][0] == pytest.approx(
        100 * np.tan(1.5) / 2.6 / 4.9 - 1, rel=1e-4
    )


def test_the_g_g_ellipse_power_limit_when_accelerating() -> None:
    # constant a = +6 from 14.8 m/s for 1 s: node a = 5.5 (nearest 0), a_long_bar = 11.5 * 7.4 / v, worst at the
    # last node inside the acceleration phase (v = 20.2; at 20.8 the means 6 and 0 cannot be joined: a = 3)
    v = 14.8 + 6.0 * np.minimum(T, 1.0)
    got = violation_terms(trajectory(v), vehicle=PAPER)["gg_ellipse"][0]
    assert got == pytest.approx(5.5 * 20.2 / (7.4 * 11.5) - 1, rel=1e-3)
    # below v_s = 7.4 m/s there is no power limit: a = 12 from 0 for 0.5 s, node a 11.5 -> exactly on the ellipse
    v = 12.0 * np.minimum(T, 0.5)
    assert violation_terms(trajectory(v), vehicle=PAPER)["gg_ellipse"][0] == pytest.approx(0.0, abs=1e-4)


def test_a_one_step_jump_uses_the_mean_of_the_neighbouring_accelerations() -> None:
    # v steps from 20 to 22 in one interval: means 0 | 20 | 0 m/s^2; the jerk bound cannot join them, so the node
    # a is their mean, 10, at v = 22: sqrt((10 * 22 / (7.4 * 11.5))^2) - 1
    v = np.full(31, 20.0)
    v[16:] = 22.0
    got = violation_terms(trajectory(v), vehicle=PAPER)["gg_ellipse"][0]
    assert got == pytest.approx(10.0 * 22.0 / (7.4 * 11.5) - 1, rel=1e-4)


def test_lateral_and_longitudinal_add_inside_the_ellipse() -> None:
    # 60 % of the lateral limit and 80 % of the braking limit: exactly on the ellipse (0.36 + 0.64 = 1)
    v = 20.0 - (0.8 * 11.5 + 0.5) * T
    delta = np.arctan(0.6 * 4.9 * 2.6 / v**2)
    assert violation_terms(trajectory(v, delta), vehicle=PAPER)["gg_ellipse"][0] == pytest.approx(0.0, abs=1e-4)
    delta = np.arctan(0.7 * 4.9 * 2.6 / v**2)
    assert violation_terms(trajectory(v, delta), vehicle=PAPER)["gg_ellipse"][0] == pytest.approx(
        np.sqrt(0.49 + 0.64) - 1, rel=1e-3
    )


def test_the_worst_term_is_the_answer_and_the_vehicle_is_respected() -> None:
    v = np.full(31, 10.0)
    delta = np.zeros(31)
    delta[25:] = 0.6  # a step of 0.6 rad: rate 6 rad/s = 14 x the bound; also lateral 10^2 tan 0.6 / 2.6 / 4.9
    t = trajectory(v, delta)
    terms = violation_terms(t, vehicle=PAPER)
    got = kinematic_violation(t, vehicle=PAPER)
    assert got.dtype == np.float32 and got.shape == (1,)
    assert got[0] == pytest.approx(max(v[0] for v in terms.values()), rel=1e-6)
    assert got[0] == pytest.approx(0.6 / DT_S / 0.4 - 1, rel=1e-4)
    assert kinematic_violation(t, dataclasses.replace(PAPER, v_delta_max_rad_s=12.0))[0] == pytest.approx(
        100 * np.tan(0.6) / 2.6 / 4.9 - 1, rel=1e-4
    )
    assert all((value >= 0).all() for value in terms.values())


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_empty_batches_two_sample_trajectories_and_non_finite_input() -> None:
    empty = kinematic_violation(np.zeros((0, 31, 5), np.float32), vehicle=PAPER)
    assert empty.shape == (0,) and empty.dtype == np.float32
    short = violation_terms(np.zeros((2, 2, 5), np.float32), vehicle=PAPER)
    assert short["jerk"].tolist() == [0.0, 0.0]
    bad = trajectory(np.full(31, 10.0))
    bad[0, 5, 2] = np.inf
    both = np.concatenate([bad, trajectory(np.full(31, 10.0))])
    assert kinematic_violation(both, vehicle=PAPER).tolist() == [np.inf, 0.0]


def test_small_accelerations_are_power_limited_above_v_s() -> None:
    # a = 1.4 m/s^2 from 24 m/s (node a 0.9, nearest 0) with 98 % of the lateral limit at every sample: the power
    # limit a_long_bar = 11.5 * 7.4 / v makes the longitudinal share (0.9 v / 85.1)^2, worst at the last sample
    v = 24.0 + 1.4 * T
    delta = np.arctan(0.98 * 4.9 * 2.6 / v**2)
    got = violation_terms(trajectory(v, delta), vehicle=PAPER)["gg_ellipse"][0]
    want = np.sqrt((0.9 * v[-1] / (7.4 * 11.5)) ** 2 + 0.98**2) - 1
    assert got == pytest.approx(want, rel=1e-3) and want > 0.02


def test_terms_are_per_trajectory_and_scaled_by_the_vehicle() -> None:
    slow = trajectory(np.full(31, 5.0))
    slow[0, 7, 2] = -2.8
    both = np.concatenate([slow, trajectory(np.full(31, 5.0))])
    assert violation_terms(both, vehicle=PAPER)["speed"].tolist() == pytest.approx([0.1, 0.0])
    delta = np.full(31, 0.6)
    terms = violation_terms(trajectory(np.zeros(31), delta), dataclasses.replace(PAPER, delta_max_rad=0.5))
    assert terms["steering"][0] == pytest.approx(0.2, rel=1e-5)
    v = 15.0 + 0.5 * 30.0 * T**2  # jerk 30 m/s^3 against a bound of 20: 50 % over
    assert violation_terms(trajectory(v), dataclasses.replace(PAPER, j_long_max_m_s3=20.0))["jerk"][0] == pytest.approx(
        0.5, 1e-3
    )


def test_steering_and_its_rate_are_per_trajectory_in_either_direction() -> None:
    calm = trajectory(np.full(31, 5.0))
    left, right = trajectory(np.full(31, 5.0)), trajectory(np.full(31, 5.0))
    left[0, 20:, 3] = 1.1  # steering 10 % over, and a step of 1.1 rad in one sample
    right[0, 20:, 3] = -1.2
    terms = violation_terms(np.concatenate([calm, left, calm, right]), vehicle=PAPER)
    assert terms["steering"].tolist() == pytest.approx([0.0, 0.1, 0.0, 0.2], abs=1e-6)
    assert terms["steering_rate"].tolist() == pytest.approx([0.0, 1.1 / DT_S / 0.4 - 1, 0.0, 1.2 / DT_S / 0.4 - 1],
                                                            rel=1e-5)  # fmt: skip
    short = violation_terms(np.zeros((3, 2, 5), np.float32), vehicle=PAPER)
    assert short["jerk"].tolist() == [0.0, 0.0, 0.0]
