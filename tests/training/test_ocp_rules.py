"""The OCP's boundary conditions, path bounds and feasibility rule (SPEC "The optimal control problem"), checked
on the NLP's own bounds and on small real CasADi solves; the mirror symmetry y -> -y of its solutions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.training.ocp import (
    FEASIBILITY_TOL,
    IA,
    IDELTA,
    IJ,
    ITHETA,
    IV,
    IVDELTA,
    IX,
    IY,
    JerkOptimalOcp,
    _status_text,
    cached_ocp,
    converged,
    solve_cold,
)

QUERY = np.array([15.0, 0.05, 45.0, 2.0, 0.16])


@pytest.fixture(scope="module")
def ocp() -> JerkOptimalOcp:
    return JerkOptimalOcp("fatrop", max_iter=100)


def test_the_boundary_conditions_are_fixed_bounds(ocp: JerkOptimalOcp) -> None:
    lbx, ubx = ocp.bounds(QUERY)
    first, last = ocp.state_index[0], ocp.state_index[-1]
    fixed = {first[IX]: 0.0, first[IY]: 0.0, first[ITHETA]: 0.0, first[IV]: 15.0, first[IDELTA]: 0.05,
             last[IX]: 45.0, last[IY]: 2.0, last[ITHETA]: 0.16, last[IDELTA]: 0.0, last[IA]: 0.0}  # fmt: skip
    for index, value in fixed.items():
        assert lbx[index] == ubx[index] == value, index
    # everything else is free within the path bounds: a(0) and v(T) included
    free = np.setdiff1d(np.arange(ocp.n_w), list(fixed))
    assert (lbx[free] < ubx[free]).all()
    assert (lbx[first[IA]], ubx[first[IA]]) == (PAPER.a_min_m_s2, np.inf)
    assert (lbx[last[IV]], ubx[last[IV]]) == (0.0, 28.0)
    # the template is not changed by a query
    lbx2, ubx2 = ocp.bounds(np.array([1.0, -0.1, 3.0, -1.0, -0.3]))
    assert lbx2[first[IV]] == 1.0 and lbx2[last[IY]] == -1.0 and ubx2[last[ITHETA]] == pytest.approx(-0.3)
    assert lbx[first[IV]] == 15.0


def test_the_path_bounds_at_every_node(ocp: JerkOptimalOcp) -> None:
    lbx, ubx = ocp.bounds(QUERY)
    ix, iu = ocp.state_index[1:-1], ocp.control_index
    assert ocp.n_w == 31 * 6 + 30 * 2 and iu.shape == (30, 2)
    for column, lo, hi in [(IDELTA, -1.0, 1.0), (IV, 0.0, 28.0), (IA, -11.5, np.inf), (IX, -np.inf, np.inf),
                           (IY, -np.inf, np.inf), (ITHETA, -np.inf, np.inf)]:  # fmt: skip
        assert (lbx[ix[:, column]] == lo).all() and (ubx[ix[:, column]] == hi).all(), column
    assert (lbx[iu[:, IJ]] == -10.0).all() and (ubx[iu[:, IJ]] == 10.0).all()
    assert (lbx[iu[:, IVDELTA]] == -0.4).all() and (ubx[iu[:, IVDELTA]] == 0.4).all()


def test_the_path_bounds_follow_the_vehicle() -> None:

    vehicle = dataclasses.replace(
        PAPER,
        delta_max_rad=0.5,
        v_max_m_s=20.0,
        a_min_m_s2=-8.0,
        j_long_max_m_s3=5.0,
        v_delta_max_rad_s=0.2,
    )
    other = JerkOptimalOcp("ipopt", vehicle)
    lbx, ubx = other.bounds(QUERY)
    ix, iu = other.state_index[1:-1], other.control_index
    assert (ubx[ix[:, IDELTA]] == 0.5).all() and (lbx[ix[:, IDELTA]] == -0.5).all()
    assert (ubx[ix[:, IV]] == 20.0).all() and (lbx[ix[:, IV]] == 0.0).all() and (lbx[ix[:, IA]] == -8.0).all()
    assert (ubx[iu[:, IJ]] == 5.0).all() and (lbx[iu[:, IVDELTA]] == -0.2).all()


def test_the_constraint_violation_is_the_largest_excess(ocp: JerkOptimalOcp) -> None:
    lbx, ubx = ocp.bounds(QUERY)
    w = np.clip(np.zeros(ocp.n_w), lbx, ubx)
    g = np.zeros(ocp.n_g)  # dynamics gaps closed, g-g values 0 (inside)
    assert ocp.constraint_violation(w, g, lbx, ubx) == 0.0
    for where, delta, want in [("w", +0.3, 0.3), ("w", -0.2, 0.2)]:
        bad = w.copy()
        index = ocp.state_index[5, IDELTA]
        bad[index] = (ubx[index] if delta > 0 else lbx[index]) + delta
        assert ocp.constraint_violation(bad, g, lbx, ubx) == pytest.approx(want), where
    dynamics = np.flatnonzero(ocp._g_is_dynamics)
    ellipse = np.flatnonzero(~ocp._g_is_dynamics)
    assert dynamics.size == 30 * 6 and ellipse.size == 30
    for index, value, want in [(dynamics[7], -0.25, 0.25), (dynamics[9], 0.125, 0.125), (ellipse[3], 1.5, 0.5),
                               (ellipse[4], -50.0, 0.0)]:  # fmt: skip
        bad = g.copy()
        bad[index] = value
        assert ocp.constraint_violation(w, bad, lbx, ubx) == pytest.approx(want)
    both_w, both_g = w.copy(), g.copy()
    both_w[ocp.control_index[2, IJ]] = 10.4
    both_g[dynamics[0]] = 0.1
    assert ocp.constraint_violation(both_w, both_g, lbx, ubx) == pytest.approx(0.4)


def test_a_solve_reports_what_the_solver_did(ocp: JerkOptimalOcp) -> None:
    sol = ocp.solve(QUERY)
    assert sol.feasible and sol.success and converged(sol)
    assert sol.attempt == "fatrop" and sol.status == "SOLVER_RET_SUCCESS" and 0 < sol.iterations < 100
    assert sol.states.shape == (31, 6) and sol.controls.shape == (31, 2) and (sol.controls[30] == 0).all()
    np.testing.assert_array_equal(sol.states, sol.primal[ocp.state_index])
    np.testing.assert_array_equal(sol.controls[:30], sol.primal[ocp.control_index])
    assert sol.dual_g.shape == (ocp.n_g,) and sol.dual_x.shape == (ocp.n_w,)
    assert sol.constraint_violation < FEASIBILITY_TOL and sol.solve_time_s > 0 and sol.cost > 0
    np.testing.assert_array_equal(sol.query, QUERY)
    np.testing.assert_allclose(sol.trajectory()[[0, -1]], [[0, 0, 15, 0.05, 0], [45, 2, sol.states[-1, IV], 0, 0.16]],
                               atol=1e-9)  # fmt: skip
    warm = ocp.solve(QUERY + np.array([0.0, 0.0, 0.5, 0.0, 0.0]), warm_start=sol)
    assert warm.attempt == "fatrop-warm" and warm.feasible and warm.iterations < sol.iterations + 5
    assert warm.states[-1, IX] == pytest.approx(45.5, abs=1e-7)
    ipopt = JerkOptimalOcp("ipopt", max_iter=100).solve(QUERY)
    assert ipopt.status == "Solve_Succeeded" and ipopt.attempt == "ipopt"
    np.testing.assert_allclose(ipopt.states, sol.states, atol=1e-4)


def test_success_with_a_violated_constraint_is_not_feasible() -> None:
    # fatrop with a loose tolerance reports success at a point that violates a constraint by ~4e-6 (> 1e-6)
    loose = JerkOptimalOcp("fatrop", tol=1e-1)
    sol = loose.solve(np.array([10.0, 0.1, 25.0, 4.0, 0.5]))
    assert sol.success and sol.status == "SOLVER_RET_SUCCESS"
    assert FEASIBILITY_TOL < sol.constraint_violation < 1e-4
    assert not sol.feasible and not converged(sol)


def test_the_feasibility_rule_of_one_attempt(ocp: JerkOptimalOcp) -> None:
    ok = ocp.solve(QUERY)
    assert converged(ok)
    assert converged(dataclasses.replace(ok, constraint_violation=0.99e-6))
    assert not converged(dataclasses.replace(ok, constraint_violation=1e-6))
    assert not converged(dataclasses.replace(ok, success=False))
    assert not converged(dataclasses.replace(ok, status="Solved_To_Acceptable_Level"))
    assert converged(dataclasses.replace(ok, status="Solve_Succeeded"))


def test_status_text() -> None:
    assert _status_text({"return_status": "Solve_Succeeded"}) == "Solve_Succeeded"
    assert _status_text({"return_status": 0, "unified_return_status": "SOLVER_RET_SUCCESS"}) == "SOLVER_RET_SUCCESS"
    assert _status_text({"return_status": 3}) == "3"
    assert _status_text({}) == "None"


def test_one_cached_ocp_per_configuration() -> None:
    a = cached_ocp("fatrop", 35)
    assert cached_ocp("fatrop", 35) is a and cached_ocp("fatrop", 36) is not a
    assert a.solver_name == "fatrop" and a.max_iter == 35
    assert cached_ocp("ipopt").solver_name == "ipopt" and cached_ocp().solver_name == "fatrop"
    assert cached_ocp().max_iter == 35
    with pytest.raises(ValueError, match="solver must be fatrop or ipopt, got 'snopt'"):
        cached_ocp("snopt")


def test_a_cold_solve_without_a_stall_is_one_attempt() -> None:
    sol = solve_cold(QUERY)
    assert sol.feasible and sol.attempt == "fatrop" and [a.name for a in sol.attempts] == ["fatrop"]
    (attempt,) = sol.attempts
    assert attempt.feasible and attempt.status == sol.status and attempt.iterations == sol.iterations
    assert attempt.as_dict()["name"] == "fatrop" and attempt.constraint_violation == sol.constraint_violation
    ipopt = solve_cold(QUERY, solver="ipopt")
    assert ipopt.attempt == "ipopt" and ipopt.feasible


# ---------------------------------------------------------------------------------------------------------------
# Mirror symmetry: the OCP is symmetric under y -> -y (delta, theta, the end pose's y and yaw change sign), so the
# mirrored query's solution is the mirrored solution. Few examples: each is two real solves.
# ---------------------------------------------------------------------------------------------------------------
MIRROR = np.array([1.0, -1.0, -1.0, 1.0, -1.0, 1.0])  # OCP state order x, y, delta, v, theta, a


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    v0=st.floats(4.0, 20.0),
    delta0=st.floats(-0.04, 0.04),
    lateral=st.floats(-4.0, 4.0),
    thetaf=st.floats(-0.4, 0.4),
    ahead=st.floats(-0.1, 0.1),
)
def test_mirrored_queries_have_mirrored_solutions(
    ocp: JerkOptimalOcp, v0: float, delta0: float, lateral: float, thetaf: float, ahead: float
) -> None:
    query = np.array([v0, delta0, v0 * 3.0 * (1.0 + ahead), lateral, thetaf])
    sol = ocp.solve(query)
    assume(sol.feasible)
    mirrored = ocp.solve(query * [1, -1, 1, -1, -1])
    assert mirrored.feasible
    np.testing.assert_allclose(mirrored.states, sol.states * MIRROR, atol=1e-5)
    np.testing.assert_allclose(mirrored.controls, sol.controls * [1.0, -1.0], atol=1e-4)
    assert mirrored.cost == pytest.approx(sol.cost, rel=1e-6, abs=1e-9)


def test_defaults_time_and_the_iteration_cap() -> None:
    ocp = JerkOptimalOcp()
    assert ocp.solver_name == "fatrop" and ocp.max_iter == 35
    sol = ocp.solve(QUERY)
    assert 0 < sol.solve_time_s < 10
    capped = solve_cold(np.array([28.0, 0.0, 3.0, 0.0, 0.0]), max_iter=3)  # unreachable: runs to its cap
    assert capped.attempts[0].iterations <= 4 and not capped.feasible  # fatrop counts from 0
    assert all(0 < a.solve_time_s < 10 for a in capped.attempts)
