"""The drive's vehicle side without CommonRoad: the KS simulation, the tracker, the braking plan, the frames."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from mp_rbfn.kernel.contract import TIME_GRID
from mp_rbfn.planner.commonroad.drive import BRAKE_M_S2, braking_plan
from mp_rbfn.planner.commonroad.problem import Goal, TrajectoryObstacle, VehicleParameters
from mp_rbfn.planner.commonroad.vehicle import INPUT_MARGIN, simulate, track, tracking_input
from mp_rbfn.planner.geometry import Footprint

BMW = VehicleParameters(4.508, 1.61, 1.156, 1.422, 1.066, 0.4, 11.5, 7.319, 50.8)


def test_simulation_drives_a_circle_of_the_ks_radius() -> None:
    x = np.array([0.0, 0.0, 0.1, 5.0, 0.0])
    for _ in range(10):
        x = simulate(x, np.zeros(2), 0.1, BMW)
    radius = BMW.wheelbase_m / np.tan(0.1)
    assert abs(x[4] - 5.0 / radius) < 1e-9  # theta' = v tan(delta) / L, 1 s
    assert abs(np.hypot(x[0], x[1] - radius) - radius) < 1e-6  # on the circle around (0, R)


def test_inputs_stay_inside_commonroads_bounds() -> None:
    x = np.array([0.0, 0.0, 0.0, 20.0, 0.0])
    u = tracking_input(x, target_delta=0.5, target_v=30.0, dt=0.1, p=BMW)
    assert abs(u[0]) <= INPUT_MARGIN * BMW.steering_rate_max_rad_s + 1e-12
    assert u[1] <= BMW.a_max_m_s2 * BMW.v_switch_m_s / 20.0  # the v_switch limit above 7.3 m/s
    stop = tracking_input(np.array([0.0, 0.0, 0.0, 0.5, 0.0]), 0.0, -3.0, 0.1, BMW)
    assert stop[1] == -5.0  # brakes to v = 0, never reverses


def test_tracker_returns_to_a_plan_it_is_beside() -> None:
    plan = np.zeros((len(TIME_GRID), 5))  # straight along y = 0 at 10 m/s
    plan[:, 0], plan[:, 2] = 10.0 * TIME_GRID, 10.0
    x = np.array([0.0, -0.5, 0.0, 10.0, 0.0])  # half a metre to the right of it
    ys = []
    for _ in range(30):
        x = simulate(x, track(x, plan, TIME_GRID, 0.1, BMW), 0.1, BMW)
        plan[:, 0] += 1.0  # the plan moves on with the car (replanned from the new state)
        ys.append(x[1])
    assert abs(ys[-1]) < 0.15 and max(ys) < 0.3  # closes the gap without a large overshoot


def test_braking_plan_stops_along_the_path() -> None:
    plan = braking_plan(np.array([1.0, 2.0, 0.0, 8.0, np.pi / 2]), 2.6)
    assert plan.shape == (len(TIME_GRID), 5)
    assert plan[-1, 2] == 0.0 and np.all(np.diff(plan[:, 2]) <= 0)
    np.testing.assert_allclose(plan[-1, 1] - 2.0, 8.0**2 / (2 * BRAKE_M_S2), atol=1e-9)
    np.testing.assert_allclose(plan[:, 0], 1.0, atol=1e-9)


def test_scenario_trajectories_are_interpolated_and_absent_outside() -> None:
    track_rows = np.array([[0.0, 0.0, 0.0, 0.0, 10.0], [1.0, 10.0, 0.0, 0.0, 10.0]])
    ob = TrajectoryObstacle(0.0, 0.0, 0.0, 10.0, Footprint(4.8, 2.0, 0.0), track=track_rows)
    pose = ob.predict(np.array([0.5, 2.0]))
    np.testing.assert_allclose(pose[0], [5.0, 0.0, 0.0])
    assert pose[1, 0] > 1e5  # after its trajectory ends it is gone
    goal = Goal((14.6, 14.7), None, None, (), (100.0, 300.0))
    assert goal.s_target == 200.0 and 14.6 < goal.t_target < 14.7


def test_the_project_side_imports_no_commonroad() -> None:
    code = (
        "import sys, mp_rbfn.planner.commonroad.drive, mp_rbfn.planner.commonroad.cli, mp_rbfn.planner.cli; "
        "bad = [m for m in sys.modules if m.startswith(('commonroad', 'torch', 'casadi'))]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
