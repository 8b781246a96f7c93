"""The driven-motion figures of ``mp-rbfn demo``, ``drive`` and ``compare`` (``mp_rbfn.planner.motion``) on speed
profiles whose figures are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mp_rbfn.planner.motion import motion_figures


def test_motion_figures_of_a_constant_jerk_speed_profile() -> None:
    # v = 20 - 5 t^2 (jerk -10 m/s^3 from a = 0), samples every 0.1 s for 1 s: the speed differences give the
    # acceleration between samples, -10 (t_k + 0.05), whose differences are -10 exactly
    t = 0.1 * np.arange(11)
    figures = motion_figures(20.0 - 5.0 * t**2, np.zeros_like(t), 0.1, 2.6)
    assert figures.max_jerk_m_s3 == pytest.approx(10.0, rel=1e-9)
    assert figures.rms_jerk_m_s3 == pytest.approx(10.0, rel=1e-9)
    assert figures.max_abs_accel_m_s2 == pytest.approx(9.5, rel=1e-9)
    assert figures.max_lat_accel_m_s2 == 0.0


def test_motion_figures_of_a_steady_turn() -> None:
    # 10 m/s on a circle of curvature 0.05 1/m (tan(delta) = 0.05 l): 5 m/s^2 sideways, nothing longitudinal
    wheelbase = 2.5789
    delta = np.full(31, math.atan(0.05 * wheelbase))
    figures = motion_figures(np.full(31, 10.0), -delta, 0.1, wheelbase)  # a right turn counts the same
    assert figures.max_lat_accel_m_s2 == pytest.approx(5.0, rel=1e-9)
    assert figures.max_jerk_m_s3 == figures.rms_jerk_m_s3 == figures.max_abs_accel_m_s2 == 0.0
    one = motion_figures(np.array([3.0]), np.array([0.0]), 0.1, wheelbase)
    assert math.isnan(one.max_jerk_m_s3) and math.isnan(one.max_abs_accel_m_s2)


def test_a_switch_of_plan_shows_as_a_step_in_the_acceleration() -> None:
    # 1 m/s^2 for 1 s, then -2 m/s^2: one step of 3 m/s^2 between consecutive 0.1 s steps, a jerk of 30 m/s^3 once
    a = np.r_[np.full(10, 1.0), np.full(10, -2.0)]
    v = 10.0 + np.r_[0.0, np.cumsum(a) * 0.1]
    figures = motion_figures(v, np.zeros_like(v), 0.1, 2.6)
    assert figures.max_accel_step_m_s2 == pytest.approx(3.0, rel=1e-9)
    assert figures.max_jerk_m_s3 == pytest.approx(30.0, rel=1e-9)
    assert figures.rms_jerk_m_s3 == pytest.approx(30.0 / math.sqrt(19), rel=1e-9)  # one spike in 19 differences
    assert figures.as_json()["max_jerk_m_s3"] == pytest.approx(30.0)
    assert motion_figures(np.array([3.0]), np.array([0.0]), 0.1, 2.6).as_json()["rms_jerk_m_s3"] is None
