"""The paper's jerk-minimal OCP (Section II-A, SPEC "The optimal control problem"), built once.

The NLP is assembled a single time per process as a CasADi ``nlpsol``; every query only changes the
variable bounds (the boundary conditions, eq. 9) and the initial guess, so a solve costs one IPOPT or
fatrop run and nothing else. Decision variables are ordered stage-wise,
``[x_0, u_0, x_1, u_1, ..., x_29, u_29, x_30]``, and each stage's constraints follow its variables,
which is the structure fatrop needs and costs IPOPT nothing.

State  x = [x, y, delta, v, theta, a]   (SPEC order; m, m, rad, m/s, rad, m/s^2)
Control u = [j_long, v_delta]           (m/s^3, rad/s), zero-order hold over each 0.1 s interval
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
import time
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np

from mp_rbfn.kernel.contract import (
    DT_S,
    JERK_NORMALISATION_M_S3,
    N_NODES,
    OCP_MAX_ITER,
    OCP_TO_SERVED,
    query_fields,
    r_max,
)
from mp_rbfn.kernel.errors import MpRbfnError
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile

NX, NU = 6, 2
N_INTERVALS = N_NODES - 1
# Index of each state inside x (SPEC order).
IX, IY, IDELTA, IV, ITHETA, IA = range(NX)
IJ, IVDELTA = range(NU)

SolverName = Literal["ipopt", "fatrop"]
FEASIBILITY_TOL = 1e-6  # SPEC: a solve is feasible only below this constraint violation
WARM_MU_INIT = 1e-3  # barrier start for warm starts (measured best of 1e-1 .. 1e-6 on a grid task)
# Feasible grid solves converge in <= 31 iterations (measured); infeasible ones run to this cap.
DEFAULT_MAX_ITER = OCP_MAX_ITER
# Cold-solve fallback (``solve_cold``): fatrop sometimes stalls next to the optimum (SOLVER_RET_UNKNOWN with a
# violation ~1e-8, at or before its cap); infeasible queries end with violations >= 1e-3 (measured on the off-grid
# fixture, benchmarks/bench_ocp_fallback.py). Only a stalled solve below this violation is retried.
FALLBACK_MAX_VIOLATION = 1e-4
FALLBACK_MIN_ITER = 100  # the fallback attempts' iteration cap is at least this
# IPOPT's "acceptable" stop (tol 1e-6 over 15 iterations) is not convergence to our tol: the chain does not count it.
NOT_CONVERGED_STATUSES = frozenset({"Solved_To_Acceptable_Level"})
# --jit: CasADi's "shell" compiler runs the system C compiler (gcc) on the generated code at -O2 (measured by
# benchmarks/bench_ocp_jit.py: median cold solve 2.79 -> 2.00 ms for 16.8 s of compilation of both solvers; higher
# levels not measured).
JIT_COMPILER = "gcc"  # CasADi's ShellCompiler default, passed explicitly
JIT_FLAGS = ["-O2"]


class OcpBuildError(MpRbfnError):
    """The OCP cannot be built as asked (e.g. --jit without a C compiler)."""


def require_jit_compiler() -> None:
    """Raise OcpBuildError unless the system C compiler that --jit runs is on PATH."""
    if shutil.which(JIT_COMPILER) is None:
        raise OcpBuildError(f"--jit compiles the OCP with the system C compiler, but there is no {JIT_COMPILER!r} "
                            "on PATH: install one (e.g. gcc) or leave --jit out")  # fmt: skip


@dataclass(frozen=True)
class Attempt:
    """One solver run of a cold solve's fallback chain (``solve_cold``)."""

    name: str  # "fatrop", "ipopt-warm" (from the previous attempt's iterate and multipliers), "ipopt"
    status: str
    iterations: int
    solve_time_s: float
    constraint_violation: float
    feasible: bool  # under the chain's rule: success, a converged status, violation < FEASIBILITY_TOL

    def as_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Solution:
    """One OCP solve. Arrays are float64; ``states`` is [31, 6] (OCP order), ``controls`` [31, 2]."""

    query: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    feasible: bool
    success: bool
    status: str
    iterations: int
    solve_time_s: float
    constraint_violation: float
    cost: float
    primal: np.ndarray  # the raw decision vector, reusable as a warm start
    dual_g: np.ndarray
    dual_x: np.ndarray
    # Which attempt this is: the solver's name, "-warm" when warm-started ("ipopt-warm"); ``solve_cold`` reports
    # every attempt it made in ``attempts`` (and then ``solve_time_s`` and ``iterations`` are their totals).
    attempt: str = ""
    attempts: tuple[Attempt, ...] = ()

    def trajectory(self) -> np.ndarray:
        """[31, 5] in the served order [x, y, v, delta, theta]."""
        return self.states[:, OCP_TO_SERVED]


# ----------------------------------------------------------------------------------------------
# Model (paper eqs. 1, 3, 7)
# ----------------------------------------------------------------------------------------------
def dynamics(x: ca.SX, u: ca.SX, veh: VehicleProfile) -> ca.SX:
    """Eq. 1, kinematic single-track model at the rear axle."""
    v, delta, theta = x[IV], x[IDELTA], x[ITHETA]
    return ca.vertcat(
        v * ca.cos(theta),
        v * ca.sin(theta),
        u[IVDELTA],
        x[IA],
        v / veh.wheelbase_m * ca.tan(delta),
        u[IJ],
    )


def heun_step(x: ca.SX, u: ca.SX, veh: VehicleProfile, dt: float = DT_S) -> ca.SX:
    """Explicit Heun (RK2) step with the control held constant over the interval."""
    k1 = dynamics(x, u, veh)
    k2 = dynamics(x + dt * k1, u, veh)
    return x + 0.5 * dt * (k1 + k2)


def lateral_acceleration(x: ca.SX, veh: VehicleProfile) -> ca.SX:
    """v * theta_dot = v^2 tan(delta) / l_wb [m/s^2]."""
    return x[IV] ** 2 * ca.tan(x[IDELTA]) / veh.wheelbase_m


def lateral_jerk(x: ca.SX, u: ca.SX, veh: VehicleProfile) -> ca.SX:
    """Eq. 7: d/dt (v theta_dot) = 2 v a tan(delta) / l + v^2 v_delta / (l cos^2 delta) [m/s^3]."""
    v, a, delta = x[IV], x[IA], x[IDELTA]
    return (2 * v * a * ca.tan(delta) + v**2 * u[IVDELTA] / ca.cos(delta) ** 2) / veh.wheelbase_m


def gg_ellipse(x: ca.SX, veh: VehicleProfile) -> ca.SX:
    """Eq. 2 last row + 1: (a / a_long_bar(a, v))^2 + (a_lat / a_max_lat)^2, must be <= 1.

    a_long_bar (eq. 3) is a_max * v_s / v when accelerating above v_s and a_max otherwise (braking
    is not power-limited). The switch on sign(a) multiplies a^2, so the expression is C^1 in a.
    """
    a, v = x[IA], x[IV]
    power_limit = ca.fmax(1.0, v / veh.v_switch_m_s) ** 2  # (a_max / a_long_bar)^2 for a > 0
    long_ratio_sq = (a / veh.a_max_long_m_s2) ** 2 * ca.if_else(a > 0, power_limit, 1.0)
    return long_ratio_sq + (lateral_acceleration(x, veh) / veh.a_max_lat_m_s2) ** 2


def stage_cost(x: ca.SX, u: ca.SX, veh: VehicleProfile, dt: float = DT_S) -> ca.SX:
    """Eq. 5 integrand with w1 = w2 = 1 / 10^2: both jerks normalised by 10 m/s^3."""
    j_norm = JERK_NORMALISATION_M_S3
    return ((u[IJ] / j_norm) ** 2 + (lateral_jerk(x, u, veh) / j_norm) ** 2) * dt


# ----------------------------------------------------------------------------------------------
# The NLP, built once
# ----------------------------------------------------------------------------------------------
class JerkOptimalOcp:
    """The parametric OCP: build once, then ``solve(query)`` many times.

    ``variant`` "free-a0" (the paper's: a(0) free, queries [v0, delta0, xf, yf, thetaf]) or "a0" (SPEC "Initial
    acceleration": a(0) = a0 fixed too, queries [v0, delta0, a0, xf, yf, thetaf]); the same NLP, one more fixed
    bound.

    ``solver`` is "ipopt" or "fatrop" (both ship with CasADi). ``max_iter`` bounds the cost of an
    infeasible query: feasible ones converge in a few dozen iterations. ``jit``: compile the NLP's
    functions (cost, constraints, their derivatives) with the system C compiler instead of CasADi's
    virtual machine: ~0.75x the time per solve (docs/benchmarks.md) for ~10-20 s of compilation when the
    OCP is built, so it pays for batches, not for one query.
    """

    def __init__(
        self,
        solver: SolverName = "fatrop",
        vehicle: VehicleProfile = PAPER,
        max_iter: int = DEFAULT_MAX_ITER,
        tol: float = 1e-8,
        jit: bool = False,
        variant: str = "free-a0",
    ) -> None:
        self.solver_name: SolverName = solver
        self.vehicle = vehicle
        self.variant = variant
        self.query_fields = query_fields(variant)
        self.max_iter = max_iter
        self.jit = jit
        if jit:
            require_jit_compiler()
        self._build(tol)
        self._lbx_template, self._ubx_template = self._path_bounds()
        first, last = self.state_index[0], self.state_index[-1]
        # eqs. 9-10: the start pose and (v0, delta0), the end pose, delta(T) = a(T) = 0; a(0) = a0 in the a0 variant
        fixed = [first[IX], first[IY], first[ITHETA], first[IV], first[IDELTA],
                 last[IX], last[IY], last[ITHETA], last[IDELTA], last[IA]]  # fmt: skip
        self._fixed_index = np.array(fixed + ([first[IA]] if variant == "a0" else []))

    # --- variables, dynamics, path constraints, cost -----------------------------------------
    def _build(self, tol: float) -> None:
        veh = self.vehicle
        xs = [ca.SX.sym(f"x{k}", NX) for k in range(N_NODES)]
        us = [ca.SX.sym(f"u{k}", NU) for k in range(N_INTERVALS)]
        w: list[ca.SX] = []
        g: list[ca.SX] = []
        cost = ca.SX(0)
        for k in range(N_INTERVALS):
            w += [xs[k], us[k]]
            g.append(xs[k + 1] - heun_step(xs[k], us[k], veh))  # dynamics: Heun gap closes
            g.append(gg_ellipse(xs[k], veh))  # path: g-g ellipse at node k
            cost += stage_cost(xs[k], us[k], veh)
        # Node 30: u(T) = 0 (eq. 10), so its stage cost is zero given delta(T) = a(T) = 0, and its
        # g-g value is zero too; only its state bounds remain.
        w.append(xs[-1])
        self.n_w = int(sum(v.numel() for v in w))
        self._g_is_dynamics = np.concatenate([np.r_[np.ones(NX, bool), np.zeros(1, bool)] for _ in range(N_INTERVALS)])
        self.n_g = self._g_is_dynamics.size
        self._lbg = np.where(self._g_is_dynamics, 0.0, -np.inf)
        self._ubg = np.where(self._g_is_dynamics, 0.0, 1.0)
        nlp = {"x": ca.vertcat(*w), "f": cost, "g": ca.vertcat(*g)}
        self._solver = ca.nlpsol("ocp", self.solver_name, nlp, self._solver_options(tol))
        # Warm starts keep the neighbour's multipliers and start the barrier low, near its optimum.
        self._warm_solver = ca.nlpsol("ocp_warm", self.solver_name, nlp, self._solver_options(tol, warm=True))
        # Index maps from the stage-wise decision vector to [31, 6] states and [30, 2] controls.
        stride = NX + NU
        self.state_index = (np.arange(N_NODES)[:, None] * stride + np.arange(NX)[None, :]).astype(np.int64)
        self.control_index = (np.arange(N_INTERVALS)[:, None] * stride + NX + np.arange(NU)[None, :]).astype(np.int64)

    def _solver_options(self, tol: float, warm: bool = False) -> dict[str, Any]:
        common: dict[str, Any] = {"print_time": False, "error_on_fail": False}
        if self.jit:  # CasADi writes, compiles (JIT_COMPILER via "shell") and loads the C code, then removes the files
            options = {"compiler": JIT_COMPILER, "flags": JIT_FLAGS, "verbose": False}
            common |= {"jit": True, "compiler": "shell", "jit_options": options}
        if self.solver_name == "ipopt":
            return common | {
                "ipopt": {
                    "print_level": 0,
                    "sb": "yes",
                    "tol": tol,
                    "constr_viol_tol": 1e-8,
                    "max_iter": self.max_iter,
                    "mu_strategy": "adaptive",
                    "linear_solver": "mumps",
                }
                | ({"mu_init": WARM_MU_INIT, "warm_start_init_point": "yes"} if warm else {})
            }
        # fatrop detects the stage structure from the stage-wise ordering of w and g.
        return common | {
            "structure_detection": "auto",
            "equality": [bool(e) for e in self._g_is_dynamics],
            "expand": True,
            "fatrop": {"print_level": 0, "max_iter": self.max_iter, "tol": tol}
            | ({"mu_init": WARM_MU_INIT} if warm else {}),
        }

    # --- bounds and boundary conditions (eqs. 2, 9, 10) --------------------------------------
    def _path_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        veh = self.vehicle
        lbx = np.full(self.n_w, -np.inf)
        ubx = np.full(self.n_w, np.inf)
        ix, iu = self.state_index, self.control_index
        lbx[ix[:, IDELTA]], ubx[ix[:, IDELTA]] = -veh.delta_max_rad, veh.delta_max_rad
        lbx[ix[:, IV]], ubx[ix[:, IV]] = veh.v_min_m_s, veh.v_max_m_s
        lbx[ix[:, IA]] = veh.a_min_m_s2
        lbx[iu[:, IJ]], ubx[iu[:, IJ]] = -veh.j_long_max_m_s3, veh.j_long_max_m_s3
        lbx[iu[:, IVDELTA]], ubx[iu[:, IVDELTA]] = -veh.v_delta_max_rad_s, veh.v_delta_max_rad_s
        return lbx, ubx

    def parse(self, query: np.ndarray) -> tuple[float, float, float | None, float, float, float]:
        """(v0, delta0, a0 or None, xf, yf, thetaf) of one query of this variant."""
        q = np.asarray(query, dtype=np.float64).reshape(len(self.query_fields))
        if self.variant == "a0":
            return float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(q[4]), float(q[5])
        return float(q[0]), float(q[1]), None, float(q[2]), float(q[3]), float(q[4])

    def bounds(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds for one query: path bounds plus the fixed boundary states (eqs. 9, 10)."""
        v0, delta0, a0, xf, yf, thetaf = self.parse(query)
        lbx, ubx = self._lbx_template.copy(), self._ubx_template.copy()
        # x(0) = y(0) = theta(0) = 0, v(0) = v0, delta(0) = delta0; x(T) = xf, y(T) = yf,
        # theta(T) = thetaf, delta(T) = 0, a(T) = 0; a(0) = a0 in the a0 variant.
        values = np.array([0.0, 0.0, 0.0, v0, delta0, xf, yf, thetaf, 0.0, 0.0] + ([a0] if a0 is not None else []))
        lbx[self._fixed_index] = values
        ubx[self._fixed_index] = values
        return lbx, ubx

    # --- initial guess --------------------------------------------------------------------------
    def initial_guess(self, query: np.ndarray) -> np.ndarray:
        """A dynamically plausible guess: a cubic Hermite path from the start pose to the goal pose,
        travelled with the constant acceleration that covers its length in T (a0 variant: starting at a0 and
        blending into it over the first second)."""
        v0, delta0, a0, xf, yf, thetaf = self.parse(query)
        s = np.linspace(0.0, 1.0, N_NODES)
        chord = max(np.hypot(xf, yf), 1e-3)
        h10 = s**3 - 2 * s**2 + s  # Hermite basis; the start point's term vanishes (origin)
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        px = h10 * chord + h01 * xf + h11 * chord * np.cos(thetaf)
        py = h01 * yf + h11 * chord * np.sin(thetaf)
        length = float(np.sum(np.hypot(np.diff(px), np.diff(py))))
        t_end = (N_NODES - 1) * DT_S
        accel = 2.0 * (length - v0 * t_end) / t_end**2
        t = np.arange(N_NODES) * DT_S
        v = np.clip(v0 + accel * t, 0.0, self.vehicle.v_max_m_s)
        theta = np.linspace(0.0, thetaf, N_NODES)
        states = np.zeros((N_NODES, NX))
        states[:, IX], states[:, IY], states[:, IV], states[:, ITHETA] = px, py, v, theta
        states[:, IDELTA] = delta0 * (1.0 - s)
        if a0 is not None:
            fade = np.clip(1.0 - t, 0.0, 1.0)  # a(t) from a0 to the constant accel in 1 s
            states[:, IA] = fade * a0 + (1.0 - fade) * accel
            states[-1, IA] = 0.0
        w0 = np.zeros(self.n_w)
        w0[self.state_index] = states
        w0[self.control_index[:, IVDELTA]] = -delta0 / t_end
        return w0

    # --- solve ----------------------------------------------------------------------------------
    def solve(self, query: np.ndarray, warm_start: Solution | None = None) -> Solution:
        """Solve for one query ([v0, delta0, xf, yf, thetaf], a0 variant [v0, delta0, a0, xf, yf, thetaf]);
        warm-start from a neighbouring solution."""
        query = np.asarray(query, dtype=np.float64).reshape(len(self.query_fields))
        lbx, ubx = self.bounds(query)
        args: dict[str, Any] = {"lbx": lbx, "ubx": ubx, "lbg": self._lbg, "ubg": self._ubg}
        solver = self._solver
        if warm_start is not None:
            args["x0"] = np.clip(warm_start.primal, lbx, ubx)
            args["lam_x0"], args["lam_g0"] = warm_start.dual_x, warm_start.dual_g
            solver = self._warm_solver
        else:
            args["x0"] = np.clip(self.initial_guess(query), lbx, ubx)
        t0 = time.perf_counter()
        out = solver(**args)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        w = np.asarray(out["x"]).ravel()
        g = np.asarray(out["g"]).ravel()
        violation = self.constraint_violation(w, g, lbx, ubx)
        success = bool(stats.get("success", False))
        states = w[self.state_index]
        controls = np.zeros((N_NODES, NU))
        controls[:N_INTERVALS] = w[self.control_index]
        return Solution(
            query=query,
            states=states,
            controls=controls,
            feasible=success and violation < FEASIBILITY_TOL,
            success=success,
            status=_status_text(stats),
            iterations=int(stats.get("iter_count", -1)),
            solve_time_s=elapsed,
            constraint_violation=violation,
            cost=float(out["f"]),
            primal=w,
            dual_g=np.asarray(out["lam_g"]).ravel(),
            dual_x=np.asarray(out["lam_x"]).ravel(),
            attempt=self.solver_name + ("-warm" if warm_start is not None else ""),
        )

    def constraint_violation(self, w: np.ndarray, g: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> float:
        """Max violation of bounds and constraints (inf-norm), recomputed from the returned point."""
        viol_x = np.maximum(lbx - w, 0.0).max(initial=0.0), np.maximum(w - ubx, 0.0).max(initial=0.0)
        viol_g = np.maximum(self._lbg - g, 0.0).max(initial=0.0), np.maximum(g - self._ubg, 0.0).max(initial=0.0)
        return float(max(*viol_x, *viol_g))


@functools.cache
def cached_ocp(
    solver: str = "fatrop",
    max_iter: int = DEFAULT_MAX_ITER,
    jit: bool = False,
    vehicle: VehicleProfile = PAPER,
    variant: str = "free-a0",
) -> JerkOptimalOcp:
    """The process's one OCP per solver configuration: built on first use (~0.3 s; with ``jit`` 10-20 s of
    compilation), reused by every solve.

    Worker processes of dataset generation and batch solves share this cache instead of keeping their own.
    """
    if solver not in ("fatrop", "ipopt"):
        raise ValueError(f"solver must be fatrop or ipopt, got {solver!r}")
    return JerkOptimalOcp(solver, vehicle, max_iter=max_iter, jit=jit, variant=variant)  # type: ignore[arg-type]


OTHER_SOLVER: dict[str, SolverName] = {"fatrop": "ipopt", "ipopt": "fatrop"}


def converged(sol: Solution) -> bool:
    """The SPEC rule for one attempt of the chain: the solver reports success, with a status that means
    convergence to our tolerance (not IPOPT's "acceptable" stop), and the violation is below 1e-6."""
    return sol.success and sol.status not in NOT_CONVERGED_STATUSES and sol.constraint_violation < FEASIBILITY_TOL


# An end pose beyond r_max(v0) (paper eq. 17: the farthest the vehicle drives in 3 s) has no solution; from this far
# beyond it on, ``solve_cold`` says so without a solve: fatrop did not return from (10, 0, 1e10, 0, 0) (issue 26).
# The slack keeps the screen clear of the discretisation's own reach (Heun steps), which may pass r_max slightly.
UNREACHABLE_FACTOR, UNREACHABLE_SLACK_M = 1.05, 1.0
UNREACHABLE_STATUS = "UNREACHABLE"


def unreachable(query: np.ndarray, vehicle: VehicleProfile) -> bool:
    """The end pose of ``query`` (either variant: the last three fields) lies farther than any trajectory of
    ``vehicle`` reaches in 3 s (beyond 1.05 r_max(v0) + 1 m)."""
    q = np.asarray(query, dtype=np.float64).ravel()
    v0, xf, yf = float(q[0]), float(q[-3]), float(q[-2])
    return bool(np.hypot(xf, yf) > UNREACHABLE_FACTOR * float(r_max(v0, vehicle)) + UNREACHABLE_SLACK_M)


def _unreachable_solution(query: np.ndarray) -> Solution:
    nan = float("nan")
    attempt = Attempt("screen", UNREACHABLE_STATUS, 0, 0.0, nan, False)
    return Solution(
        query=query, states=np.full((N_NODES, NX), nan), controls=np.full((N_NODES, NU), nan), feasible=False,
        success=False, status=UNREACHABLE_STATUS, iterations=0, solve_time_s=0.0, constraint_violation=nan, cost=nan,
        primal=np.zeros(0), dual_g=np.zeros(0), dual_x=np.zeros(0), attempt="screen", attempts=(attempt,),
    )  # fmt: skip


def solve_cold(
    query: np.ndarray,
    solver: str = "fatrop",
    max_iter: int = DEFAULT_MAX_ITER,
    fallback: bool = True,
    jit: bool = False,
    vehicle: VehicleProfile = PAPER,
    variant: str = "free-a0",
) -> Solution:
    """A cold solve with a fallback chain (``mp-rbfn solve``, batch solves; not the warm-started flood fill).

    1. ``solver`` from the initial guess (``max_iter``);
    2. when that did not converge but stopped next to a feasible point (violation < FALLBACK_MAX_VIOLATION:
       fatrop's stall short of its tolerance), the other solver warm-started from its iterate and multipliers;
    3. if that fails too, the other solver from the initial guess.

    An end pose beyond r_max(v0) (``unreachable``) is answered infeasible, status UNREACHABLE, without a solve.
    Attempts 2 and 3 run with ``max(max_iter, FALLBACK_MIN_ITER)`` iterations. A query counts as feasible when
    one attempt satisfies ``converged``; the returned Solution is that attempt's (else the first's), with
    ``attempts`` listing every run and ``solve_time_s`` / ``iterations`` summed over them.
    """
    ocp = cached_ocp(solver, max_iter, jit, vehicle, variant)
    query = np.asarray(query, dtype=np.float64).reshape(len(ocp.query_fields))
    if unreachable(query, vehicle):  # provably infeasible, and a solver may not return from it
        return _unreachable_solution(query)
    first = ocp.solve(query)
    runs = [first]
    if fallback and not converged(first) and first.constraint_violation < FALLBACK_MAX_VIOLATION:
        other = cached_ocp(OTHER_SOLVER[solver], max(max_iter, FALLBACK_MIN_ITER), jit, vehicle, variant)
        runs.append(other.solve(query, warm_start=first))
        if not converged(runs[-1]):
            runs.append(other.solve(query))
    chosen = next((r for r in runs if converged(r)), first)
    attempts = tuple(
        Attempt(r.attempt, r.status, r.iterations, r.solve_time_s, r.constraint_violation, converged(r)) for r in runs
    )
    return dataclasses.replace(
        chosen,
        feasible=converged(chosen),
        attempts=attempts,
        solve_time_s=sum(r.solve_time_s for r in runs),
        iterations=sum(r.iterations for r in runs),
    )


def _status_text(stats: dict[str, object]) -> str:
    """IPOPT reports a status name; fatrop a number, with CasADi's unified name beside it."""
    status = stats.get("return_status")
    if isinstance(status, str):
        return status
    return str(stats.get("unified_return_status", status))
