"""Real CasADi solves of the paper's OCP, checked against an independent numpy model of the SPEC."""

from __future__ import annotations

import numpy as np
import pytest

from mp_rbfn.kernel.contract import DT_S, VEHICLE
from mp_rbfn.training.ocp import JerkOptimalOcp, Solution

TOL = 1e-6
QUERIES = [
    (10.0, 0.0, 30.0, 0.0, 0.0),
    (15.0, 0.05, 45.0, 2.0, 0.16),
    (5.0, -0.2, 15.0, -3.0, -0.64),
    (20.0, 0.0, 57.0, 3.0, 0.16),
    (8.0, 0.1, 21.0, 5.0, 0.64),
    (3.0, 0.0, 6.0, 3.0, 0.96),
    (0.0, 0.0, 3.0, 0.0, 0.0),
]


@pytest.fixture(scope="module")
def fatrop() -> JerkOptimalOcp:
    return JerkOptimalOcp("fatrop", max_iter=100)


@pytest.fixture(scope="module")
def ipopt() -> JerkOptimalOcp:
    return JerkOptimalOcp("ipopt", max_iter=200)


def f_numpy(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Paper eq. 1 in numpy; x [.., 6] = [x, y, delta, v, theta, a], u [.., 2] = [j_long, v_delta]."""
    _, _, delta, v, theta, a = np.moveaxis(x, -1, 0)
    return np.stack(
        [v * np.cos(theta), v * np.sin(theta), u[..., 1], a, v * np.tan(delta) / VEHICLE.wheelbase_m, u[..., 0]],
        axis=-1,
    )


def assert_valid(sol: Solution) -> None:
    x, u = sol.states, sol.controls
    # Dynamics: explicit Heun with zero-order-hold controls.
    k1 = f_numpy(x[:-1], u[:-1])
    k2 = f_numpy(x[:-1] + DT_S * k1, u[:-1])
    residual = x[1:] - (x[:-1] + 0.5 * DT_S * (k1 + k2))
    assert np.abs(residual).max() < TOL
    v0, delta0, xf, yf, thetaf = sol.query
    np.testing.assert_allclose(x[0, [0, 1, 4]], 0.0, atol=TOL)
    np.testing.assert_allclose(x[0, [3, 2]], [v0, delta0], atol=TOL)
    np.testing.assert_allclose(x[-1, [0, 1, 4, 2, 5]], [xf, yf, thetaf, 0.0, 0.0], atol=TOL)
    np.testing.assert_allclose(u[-1], 0.0, atol=TOL)
    assert np.all(np.abs(x[:, 2]) <= VEHICLE.delta_max_rad + TOL)
    assert np.all((x[:, 3] >= -TOL) & (x[:, 3] <= VEHICLE.v_max_m_s + TOL))
    assert np.all(x[:, 5] >= VEHICLE.a_min_m_s2 - TOL)
    assert np.all(np.abs(u[:, 0]) <= VEHICLE.j_long_max_m_s3 + TOL)
    assert np.all(np.abs(u[:, 1]) <= VEHICLE.v_delta_max_rad_s + TOL)
    # g-g ellipse (eq. 2) with a_long_bar from eq. 3: power-limited above v_s when accelerating.
    a, v, delta = x[:, 5], x[:, 3], x[:, 2]
    a_bar = np.where(a > 0, VEHICLE.a_max_long_m_s2 * np.minimum(1.0, VEHICLE.v_switch_m_s / np.maximum(v, 1e-9)),
                     VEHICLE.a_max_long_m_s2)  # fmt: skip
    a_lat = v**2 * np.tan(delta) / VEHICLE.wheelbase_m
    assert np.all((a / a_bar) ** 2 + (a_lat / VEHICLE.a_max_lat_m_s2) ** 2 <= 1.0 + TOL)


def test_straight_line_at_constant_speed_has_zero_jerk(fatrop: JerkOptimalOcp) -> None:
    sol = fatrop.solve(np.array([10.0, 0.0, 30.0, 0.0, 0.0]))
    assert sol.feasible
    np.testing.assert_allclose(sol.states[:, 3], 10.0, atol=1e-6)
    np.testing.assert_allclose(sol.controls, 0.0, atol=1e-6)
    np.testing.assert_allclose(sol.states[:, 1], 0.0, atol=1e-6)
    assert sol.cost < 1e-10
    assert_valid(sol)


@pytest.mark.parametrize("query", QUERIES)
def test_solutions_satisfy_dynamics_bounds_and_boundary_conditions(fatrop: JerkOptimalOcp, query: tuple) -> None:
    sol = fatrop.solve(np.array(query))
    assert sol.feasible, sol.status
    assert sol.constraint_violation < TOL
    assert sol.trajectory().shape == (31, 5)
    assert_valid(sol)


def test_clearly_unreachable_query_is_infeasible(fatrop: JerkOptimalOcp, ipopt: JerkOptimalOcp) -> None:
    # At 28 m/s the vehicle cannot stop within 3 m (braking distance is about 34 m).
    for ocp in (fatrop, ipopt):
        sol = ocp.solve(np.array([28.0, 0.0, 3.0, 0.0, 0.0]))
        assert not sol.feasible
        assert sol.constraint_violation > TOL or not sol.success


@pytest.mark.parametrize("query", QUERIES[1:4])
def test_ipopt_and_fatrop_find_the_same_solution(fatrop: JerkOptimalOcp, ipopt: JerkOptimalOcp, query: tuple) -> None:
    a, b = fatrop.solve(np.array(query)), ipopt.solve(np.array(query))
    assert a.feasible and b.feasible
    np.testing.assert_allclose(a.trajectory(), b.trajectory(), atol=1e-4)
    assert a.cost == pytest.approx(b.cost, rel=1e-5, abs=1e-9)


def test_warm_start_from_a_neighbour_reaches_the_same_solution(fatrop: JerkOptimalOcp) -> None:
    from mp_rbfn.training.dataset.floodfill import shifted_warm_start

    neighbour = fatrop.solve(np.array([15.0, 0.0, 45.0, 3.0, 0.16]))
    query = np.array([15.0, 0.0, 48.0, 3.0, 0.16])
    warm = fatrop.solve(query, warm_start=shifted_warm_start(fatrop, neighbour, query))
    cold = fatrop.solve(query)
    assert warm.feasible and cold.feasible
    np.testing.assert_allclose(warm.trajectory(), cold.trajectory(), atol=1e-5)
    assert_valid(warm)
