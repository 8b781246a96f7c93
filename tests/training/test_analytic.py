"""The analytic baseline: quintic boundary conditions, exact straight lines, the feasibility checks, a
per-query reference of the same formulas, and its accuracy against real OCP solutions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mp_rbfn.kernel.contract import HORIZON_S, TIME_GRID
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.training.learning.data import Dataset
from mp_rbfn.training.learning.metrics import trajectory_errors
from mp_rbfn.training.paper.analytic import (
    CHECK_NAMES,
    V_EPS_M_S,
    analytic_primitives,
    default_final_speed,
    quintic_coefficients,
    rejection_counts,
    yaw_rate_limit,
)

P = np.polynomial.polynomial
L = PAPER.wheelbase_m
T = HORIZON_S


def _random_queries(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(0.5, 28.0, n)
    q = np.column_stack(
        [
            v0,
            rng.uniform(-1.0, 1.0, n),
            rng.uniform(0.0, 90.0, n),
            rng.uniform(-30.0, 30.0, n),
            rng.uniform(-1.6, 1.6, n),
        ]
    )
    return q, rng.uniform(0.0, 28.0, n)


def _at(coeffs: np.ndarray, t: float, k: int) -> np.ndarray:
    """k-th time derivative of each row's polynomial at t."""
    return np.array([P.polyval(t, P.polyder(c, k)) if k else P.polyval(t, c) for c in coeffs])


@pytest.mark.parametrize("match_heading", [False, True])
def test_boundary_conditions_hold(match_heading: bool) -> None:
    q, vf = _random_queries(200, seed=1)
    r = analytic_primitives(q, vf, match_heading=match_heading, vehicle=PAPER)
    v0, delta0, xf, yf, thetaf = q.T
    s_end = vf * np.cos(thetaf) if match_heading else vf
    d_end = vf * np.sin(thetaf) if match_heading else np.zeros_like(vf)
    zero = np.zeros_like(v0)
    expected = [
        (r.long_coeffs, 0.0, (zero, v0, zero)),
        (r.long_coeffs, T, (xf, s_end, zero)),
        (r.lat_coeffs, 0.0, (zero, zero, v0**2 * np.tan(delta0) / L)),
        (r.lat_coeffs, T, (yf, d_end, zero)),
    ]
    for coeffs, t, values in expected:
        for k, value in enumerate(values):
            np.testing.assert_allclose(_at(coeffs, t, k), value, rtol=0, atol=1e-9, err_msg=f"d^{k}/dt^{k} at t={t}")
    # The same conditions in the SPEC states.
    x, y, v, delta, theta = np.moveaxis(r.trajectories, 2, 0)
    assert vf.min() > 0.1  # a moving end, where heading and steering are defined
    np.testing.assert_allclose(r.trajectories[:, 0], np.column_stack([0 * v0, 0 * v0, v0, delta0, 0 * v0]), atol=1e-9)
    np.testing.assert_allclose(x[:, -1], xf, atol=1e-9)
    np.testing.assert_allclose(y[:, -1], yf, atol=1e-9)
    np.testing.assert_allclose(v[:, -1], vf, atol=1e-9)
    np.testing.assert_allclose(delta[:, -1], 0.0, atol=1e-9)  # zero terminal curvature (the OCP's delta(T) = 0)
    np.testing.assert_allclose(theta[:, -1], thetaf if match_heading else 0.0, atol=1e-9)
    assert r.trajectories.shape == (200, 31, 5) and r.trajectories.dtype == np.float64
    assert np.isfinite(r.trajectories).all()


def test_quintic_coefficients_match_the_linear_system() -> None:
    rng = np.random.default_rng(2)
    bc = rng.normal(size=(20, 6)) * [3, 5, 2, 40, 5, 2]
    got = quintic_coefficients(*bc.T)
    rows = [[T**j if k == 0 else math.perm(j, k) * T ** (j - k) if j >= k else 0.0 for j in range(6)] for k in range(3)]
    start = [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 2, 0, 0, 0]]
    system = np.array(start + rows, dtype=float)
    for row, b in zip(got, bc, strict=True):
        np.testing.assert_allclose(row, np.linalg.solve(system, b), rtol=1e-12, atol=1e-12)


def test_straight_query_is_the_constant_speed_line() -> None:
    r = analytic_primitives(np.array([[10.0, 0.0, 30.0, 0.0, 0.0]]), np.array([10.0]), vehicle=PAPER)
    want = np.zeros((31, 5))
    want[:, 0] = 10.0 * TIME_GRID
    want[:, 2] = 10.0
    np.testing.assert_allclose(r.trajectories[0], want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.long_coeffs[0], [0, 10, 0, 0, 0, 0], atol=1e-14)
    np.testing.assert_allclose(r.lat_coeffs[0], 0.0, atol=1e-14)
    assert r.valid[0] and all(bool(c[0]) for c in r.checks.values())
    assert set(r.checks) == set(CHECK_NAMES)
    # Both lateral modes coincide for thetaf = 0, and the heuristic end speed is v0 here.
    np.testing.assert_allclose(
        analytic_primitives(np.array([[10.0, 0.0, 30.0, 0.0, 0.0]]), vehicle=PAPER).trajectories, r.trajectories
    )
    np.testing.assert_allclose(
        analytic_primitives(np.array([[10.0, 0.0, 30.0, 0.0, 0.0]]), match_heading=True, vehicle=PAPER).trajectories,
        r.trajectories,
    )


@pytest.mark.parametrize(
    ("query", "v_final", "failing"),
    [
        # 30 m sideways in 3 s at 20 m/s: about 19 m/s^2 of lateral acceleration.
        ((20.0, 0.0, 60.0, 30.0, 0.0), 20.0, "lateral_acceleration"),
        # 60 m from standstill, arriving at v_max: faster than v_max on the way, jerk far above 10 m/s^3.
        ((0.0, 0.0, 60.0, 0.0, 0.0), 28.0, "velocity"),
        ((0.0, 0.0, 60.0, 0.0, 0.0), 28.0, "jerk"),
        ((10.0, 0.0, 120.0, 0.0, 0.0), None, "acceleration"),  # far beyond r_max(10) = 52 m
        # 20 m/s and only 20 m to a stop: the polynomial overshoots and comes back.
        ((20.0, 0.0, 20.0, 0.0, 0.0), 0.0, "forward"),
        ((20.0, 0.0, 20.0, 0.0, 0.0), 0.0, "acceleration"),
        # Full initial steering at 20 m/s: 12 rad/s of yaw rate (the implied bound is 1.7), which the
        # polynomial then has to take back within a few tenths of a second.
        ((20.0, 1.0, 40.0, 0.0, 0.0), 20.0, "yaw_rate"),
        ((20.0, 1.0, 40.0, 0.0, 0.0), 20.0, "steering_rate"),
        # A 1.6 rad end heading needs a negative terminal longitudinal speed.
        ((10.0, 0.0, 15.0, 15.0, 1.6), 10.0, "forward"),
    ],
)
def test_infeasible_query_is_rejected_by_the_right_check(
    query: tuple[float, ...], v_final: float | None, failing: str
) -> None:
    vf = None if v_final is None else np.array([v_final])
    r = analytic_primitives(np.array([query]), vf, match_heading=query[4] != 0.0, vehicle=PAPER)
    assert not r.checks[failing][0], f"{failing} should reject {query}: {rejection_counts(r)}"
    assert not r.valid[0]


def test_steering_limit_and_steering_rate_are_checked() -> None:
    # A tight turn at low speed: the curvature needs more than delta_max.
    r = analytic_primitives(np.array([[3.0, 0.0, 2.0, 6.0, 0.0]]), np.array([3.0]), vehicle=PAPER)
    assert not r.checks["steering"][0]
    # Standing start with full initial steering: delta holds delta0 while v = 0 and must return to 0 later.
    r = analytic_primitives(np.array([[0.0, 1.0, 10.0, 0.0, 0.0]]), np.array([5.0]), vehicle=PAPER)
    assert r.trajectories[0, 0, 3] == 1.0 and np.isfinite(r.trajectories).all()
    assert not r.checks["steering_rate"][0]


def test_heuristic_final_speed_and_input_checks() -> None:
    q = np.array([[10.0, 0.0, 45.0, 0.0, 0.0], [10.0, 0.0, 3.0, 0.0, 0.0], [20.0, 0.0, 120.0, 0.0, 0.0]])
    np.testing.assert_allclose(default_final_speed(q, vehicle=PAPER), [20.0, 0.0, 28.0])
    np.testing.assert_allclose(analytic_primitives(q, vehicle=PAPER).v_final, [20.0, 0.0, 28.0])
    with pytest.raises(ValueError, match=r"\[N, 5\]"):
        analytic_primitives(np.zeros((3, 4)), vehicle=PAPER)
    with pytest.raises(ValueError, match="v_final"):
        analytic_primitives(q, np.zeros(2), vehicle=PAPER)
    empty = analytic_primitives(np.zeros((0, 5)), vehicle=PAPER)
    assert empty.trajectories.shape == (0, 31, 5) and empty.valid.shape == (0,)
    assert yaw_rate_limit(vehicle=PAPER) == pytest.approx(math.sqrt(4.9 * math.tan(1.0) / 2.6))


def _reference(query: np.ndarray, v_final: float, match_heading: bool) -> tuple[np.ndarray, dict[str, bool]]:
    """One query, node by node: np.linalg.solve for the boundary systems, scalar math for the states."""
    v0, delta0, xf, yf, thetaf = (float(x) for x in query)
    s_end, d_end = (v_final * math.cos(thetaf), v_final * math.sin(thetaf)) if match_heading else (v_final, 0.0)

    def solve(b: list[float]) -> np.ndarray:
        rows: list[list[float]] = [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 2, 0, 0, 0]]
        rows += [[T**j for j in range(6)], [j * T ** (j - 1) if j else 0.0 for j in range(6)]]
        rows += [[j * (j - 1) * T ** (j - 2) if j > 1 else 0.0 for j in range(6)]]
        return np.linalg.solve(np.array(rows, dtype=float), np.array(b))

    cs = solve([0.0, v0, 0.0, xf, s_end, 0.0])
    cd = solve([0.0, 0.0, v0**2 * math.tan(delta0) / L, yf, d_end, 0.0])
    ds = [cs] + [P.polyder(cs, k) for k in (1, 2, 3)]
    dd = [cd] + [P.polyder(cd, k) for k in (1, 2, 3)]
    states, a_lat, yaw, a_long, jerk, forward = [], [], [], [], [], []
    delta, heading = delta0, 0.0
    for t in TIME_GRID:
        s, s1, s2, s3 = (float(P.polyval(t, c)) for c in ds)
        d, d1, d2, d3 = (float(P.polyval(t, c)) for c in dd)
        v = math.hypot(s1, d1)
        if v >= V_EPS_M_S:
            kappa = (s1 * d2 - d1 * s2) / v**3
            delta = math.atan(L * kappa)
            heading = math.atan2(d1, s1)
            a_lat.append(v * v * kappa)
            yaw.append(v * kappa)
            a = (s1 * s2 + d1 * d2) / v
            a_long.append((a, v))
            jerk.append((s2 * s2 + d2 * d2 - a * a + s1 * s3 + d1 * d3) / v)
        else:
            a_lat.append(0.0)
            yaw.append(0.0)
            a_long.append((s2, v))
            jerk.append(s3)
        forward.append(s1)
        states.append([s, d, v, delta, heading])
    traj = np.array(states)
    tol = 1e-6
    checks = {
        "velocity": all(PAPER.v_min_m_s - tol <= row[2] <= PAPER.v_max_m_s + tol for row in states),
        "forward": min(forward) >= -tol,
        "acceleration": all(
            PAPER.a_min_m_s2 - tol <= a <= PAPER.a_max_long_m_s2 * min(1.0, PAPER.v_switch_m_s / max(v, 1e-12)) + tol
            for a, v in a_long
        ),
        "lateral_acceleration": max(map(abs, a_lat)) <= PAPER.a_max_lat_m_s2 + tol,
        "steering": np.abs(traj[:, 3]).max() <= PAPER.delta_max_rad + tol,
        "steering_rate": (np.abs(np.diff(traj[:, 3])) / np.diff(TIME_GRID)).max() <= PAPER.v_delta_max_rad_s + tol,
        "yaw_rate": max(map(abs, yaw)) <= yaw_rate_limit(vehicle=PAPER) + tol,
        "jerk": max(map(abs, jerk)) <= PAPER.j_long_max_m_s3 + tol,
    }
    return traj, checks


@pytest.mark.parametrize("match_heading", [False, True])
def test_vectorised_equals_per_query_reference(match_heading: bool) -> None:
    q, vf = _random_queries(12, seed=3)
    q[0] = [10.0, 0.0, 30.0, 0.0, 0.0]  # the straight line
    vf[0] = 10.0
    q[1] = [0.0, 0.6, 12.0, 2.0, 0.3]  # a standing start: steering holds delta0
    q[2] = [20.0, 0.0, 20.0, 0.0, 0.0]  # coming to a stop
    vf[2] = 0.0
    q[3] = [8.0, 0.1, 27.0, 1.0, 0.16]  # a gentle, feasible lane change
    vf[3] = 9.0
    r = analytic_primitives(q, vf, match_heading=match_heading, vehicle=PAPER)
    n_valid = 0
    for i in range(len(q)):
        traj, checks = _reference(q[i], float(vf[i]), match_heading)
        np.testing.assert_allclose(r.trajectories[i], traj, rtol=1e-9, atol=1e-9, err_msg=f"query {i}")
        assert {k: bool(v[i]) for k, v in r.checks.items()} == checks, f"query {i}"
        assert bool(r.valid[i]) == all(checks.values())
        n_valid += all(checks.values())
    assert 0 < n_valid < len(q)  # the comparison covers accepted and rejected primitives


def test_blocks_do_not_change_the_result() -> None:
    q, vf = _random_queries(1500, seed=4)  # spans several evaluation blocks
    whole = analytic_primitives(q, vf, vehicle=PAPER)
    for lo, hi in ((0, 7), (500, 1100), (1400, 1500)):
        part = analytic_primitives(q[lo:hi], vf[lo:hi], vehicle=PAPER)
        np.testing.assert_array_equal(part.trajectories, whole.trajectories[lo:hi])
        for name in CHECK_NAMES:
            np.testing.assert_array_equal(part.checks[name], whole.checks[name][lo:hi])


def test_yaw_rate_check_is_implied_by_lateral_acceleration_and_steering() -> None:
    q, vf = _random_queries(3000, seed=5)
    r = analytic_primitives(q, vf, vehicle=PAPER)
    yaw_rejects = ~r.checks["yaw_rate"]
    assert yaw_rejects.any()
    assert not (yaw_rejects & r.checks["lateral_acceleration"] & r.checks["steering"]).any()


def test_accuracy_against_the_ocp_on_the_tiny_dataset(tiny_dataset: Dataset) -> None:
    q, truth = tiny_dataset.queries, tiny_dataset.trajectories
    v_final = truth[:, -1, 2]
    for match_heading in (False, True):
        r = analytic_primitives(q, v_final, match_heading=match_heading, vehicle=PAPER)
        errors = trajectory_errors(r.trajectories, truth, q)
        share = r.valid_share
        valid_only = trajectory_errors(r.trajectories[r.valid], truth[r.valid], q[r.valid]) if r.valid.any() else {}
        print(
            f"\nanalytic MP (match_heading={match_heading}) on {len(q)} OCP solutions: "
            f"position {errors['position_m']:.3f} m (RMSE {errors['position_rmse_m']:.3f} m, per yaw bin "
            f"{[round(errors[f'position_m_yaw_{y:.1f}'], 3) for y in (0.0, 0.8, 1.6)]}), "
            f"velocity {errors['velocity_m_s']:.3f} m/s, heading {errors['heading_rad']:.3f} rad; "
            f"valid share {share:.3f}, valid-only position {valid_only.get('position_m', float('nan')):.3f} m; "
            f"rejections {rejection_counts(r)}"
        )
        assert np.isfinite(errors["position_m"]) and errors["position_m"] > 0.0
        assert 0.0 < share < 1.0
