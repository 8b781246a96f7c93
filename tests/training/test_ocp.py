"""Real CasADi solves of the paper's OCP, checked against an independent numpy model of the SPEC."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.kernel.contract import DT_S
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.training.ocp import (
    FALLBACK_MAX_VIOLATION,
    JIT_COMPILER,
    JerkOptimalOcp,
    OcpBuildError,
    Solution,
    converged,
    solve_cold,
)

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
        [v * np.cos(theta), v * np.sin(theta), u[..., 1], a, v * np.tan(delta) / PAPER.wheelbase_m, u[..., 0]],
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
    assert np.all(np.abs(x[:, 2]) <= PAPER.delta_max_rad + TOL)
    assert np.all((x[:, 3] >= -TOL) & (x[:, 3] <= PAPER.v_max_m_s + TOL))
    assert np.all(x[:, 5] >= PAPER.a_min_m_s2 - TOL)
    assert np.all(np.abs(u[:, 0]) <= PAPER.j_long_max_m_s3 + TOL)
    assert np.all(np.abs(u[:, 1]) <= PAPER.v_delta_max_rad_s + TOL)
    # g-g ellipse (eq. 2) with a_long_bar from eq. 3: power-limited above v_s when accelerating.
    a, v, delta = x[:, 5], x[:, 3], x[:, 2]
    a_bar = np.where(a > 0, PAPER.a_max_long_m_s2 * np.minimum(1.0, PAPER.v_switch_m_s / np.maximum(v, 1e-9)),
                     PAPER.a_max_long_m_s2)  # fmt: skip
    a_lat = v**2 * np.tan(delta) / PAPER.wheelbase_m
    assert np.all((a / a_bar) ** 2 + (a_lat / PAPER.a_max_lat_m_s2) ** 2 <= 1.0 + TOL)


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


# --- the cold-solve fallback chain (solve_cold) ----------------------------------------------------------------
FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "offgrid.npz"
# fatrop (max_iter 100) stops with SOLVER_RET_UNKNOWN after 37 iterations at a violation ~1e-8 (the example)
STALLED = (17.0, 0.0, 51.0, 1.0, -0.32)


def test_fallback_finds_a_query_the_first_attempt_misses(fatrop: JerkOptimalOcp) -> None:
    plain = solve_cold(np.array(STALLED), "fatrop", 100, fallback=False)
    assert not plain.feasible and not plain.success and plain.constraint_violation < FALLBACK_MAX_VIOLATION
    assert [a.name for a in plain.attempts] == ["fatrop"]
    sol = solve_cold(np.array(STALLED), "fatrop", 100)
    assert sol.feasible and sol.success and sol.constraint_violation < TOL
    assert sol.attempt == "ipopt-warm" and sol.status == "Solve_Succeeded"
    assert [a.name for a in sol.attempts] == ["fatrop", "ipopt-warm"]
    assert [a.feasible for a in sol.attempts] == [False, True]
    assert sol.solve_time_s == pytest.approx(sum(a.solve_time_s for a in sol.attempts))
    assert sol.iterations == sum(a.iterations for a in sol.attempts)
    assert_valid(sol)
    # the same optimum as an IPOPT cold solve
    ref = JerkOptimalOcp("ipopt", max_iter=100).solve(np.array(STALLED))
    assert ref.feasible
    np.testing.assert_allclose(sol.trajectory(), ref.trajectory(), atol=1e-4)


def test_fallback_finds_a_fixture_query_recorded_infeasible() -> None:
    # infeasible_queries[280] of the off-grid fixture: fatrop stalls at a violation ~1e-8; the query is feasible
    query = np.load(FIXTURE)["infeasible_queries"][280].astype(np.float64)
    assert not solve_cold(query, fallback=False).feasible
    sol = solve_cold(query)
    assert sol.feasible and sol.attempt in ("ipopt-warm", "ipopt")
    assert_valid(sol)


def test_infeasible_query_stays_infeasible_without_a_retry() -> None:
    # unreachable: the last iterate is far from feasible, so no fallback runs and the answer stays "infeasible"
    sol = solve_cold(np.array([28.0, 0.0, 3.0, 0.0, 0.0]))
    assert not sol.feasible and sol.constraint_violation > FALLBACK_MAX_VIOLATION
    assert [a.name for a in sol.attempts] == ["fatrop"] and sol.attempt == "fatrop"


def test_infeasible_query_stays_infeasible_through_every_attempt(monkeypatch: pytest.MonkeyPatch) -> None:
    # with the gate opened, the chain runs all three attempts on an unreachable query and none may count
    import mp_rbfn.training.ocp as ocp_module

    monkeypatch.setattr(ocp_module, "FALLBACK_MAX_VIOLATION", np.inf)
    sol = solve_cold(np.array([28.0, 0.0, 3.0, 0.0, 0.0]), "fatrop", 30)
    assert [a.name for a in sol.attempts] == ["fatrop", "ipopt-warm", "ipopt"]
    assert not sol.feasible and not any(a.feasible for a in sol.attempts)
    assert sol.attempt == "fatrop"  # the first attempt's report


def test_acceptable_level_is_not_convergence() -> None:
    ok = JerkOptimalOcp("ipopt", max_iter=100).solve(np.array(QUERIES[1]))
    assert converged(ok)
    assert not converged(dataclasses.replace(ok, status="Solved_To_Acceptable_Level"))
    assert not converged(dataclasses.replace(ok, constraint_violation=2e-6))
    assert not converged(dataclasses.replace(ok, success=False))


def test_batch_records_the_attempt() -> None:
    from mp_rbfn.training.dataset.batch import solve_batch

    queries = np.array([STALLED, QUERIES[0], (28.0, 0.0, 3.0, 0.0, 0.0)])
    res = solve_batch(queries, workers=1, max_iter=100)
    assert res.feasible.tolist() == [True, True, False]
    assert res.attempt.tolist() == ["ipopt-warm", "fatrop", ""]
    assert res.attempts.tolist() == [2, 1, 1]
    assert {"attempt", "attempts"} <= set(res.as_npz_dict())
    plain = solve_batch(queries, workers=1, max_iter=100, fallback=False)
    assert plain.feasible.tolist() == [False, True, False]


@pytest.mark.skipif(shutil.which(JIT_COMPILER) is None, reason=f"no {JIT_COMPILER}: --jit needs a C compiler")
def test_the_jit_compiled_ocp_finds_the_same_solutions(fatrop: JerkOptimalOcp) -> None:
    compiled = JerkOptimalOcp("fatrop", max_iter=100, jit=True)  # ~10-20 s: gcc on both solvers' functions
    for query in QUERIES[:4]:
        got, want = compiled.solve(np.array(query)), fatrop.solve(np.array(query))
        assert converged(got) and converged(want)
        assert_valid(got)
        np.testing.assert_allclose(got.states, want.states, atol=1e-6)
        np.testing.assert_allclose(got.controls, want.controls, atol=1e-6)
    warm = compiled.solve(np.array(QUERIES[1]), warm_start=fatrop.solve(np.array(QUERIES[1])))
    assert converged(warm)  # the warm-start solver is compiled too


def test_jit_without_a_c_compiler_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(OcpBuildError, match=r"system C compiler.*leave --jit out"):
        JerkOptimalOcp("fatrop", jit=True)
