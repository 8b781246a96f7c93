"""OCP solve time: a naive per-query ``casadi.Opti`` + IPOPT baseline against our build-once ``JerkOptimalOcp``.

On N seeded feasible queries spread over the SPEC sampling domain, interleaved query by query, all cold-started:

- naive: a fresh ``casadi.Opti`` per query, solved with IPOPT, the way the paper's reference implementation did
  (it reported 2.4 s for 50 OCPs); its time is build + solve;
- ours: ``mp_rbfn.training.ocp.JerkOptimalOcp`` built once, with fatrop and with IPOPT;

time per solve, feasible count, the largest trajectory difference to the naive solution and the speed ratio
naive / ours.

    .venv/bin/python benchmarks/bench_ocp.py [--quick] [--write-docs]
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import cast

import casadi as ca
import common
import numpy as np

from mp_rbfn.kernel.contract import N_NODES, OCP_TO_SERVED, SamplingGrid, r_max, r_min
from mp_rbfn.kernel.vehicle import PAPER as VEHICLE  # the paper's OCP is what these benchmarks time
from mp_rbfn.training.dataset.domain import heading_bounds
from mp_rbfn.training.ocp import (
    DEFAULT_MAX_ITER,
    FEASIBILITY_TOL,
    IA,
    IDELTA,
    IJ,
    ITHETA,
    IV,
    IVDELTA,
    IX,
    IY,
    N_INTERVALS,
    NU,
    NX,
    JerkOptimalOcp,
    gg_ellipse,
    heun_step,
    stage_cost,
)

SELECTION_MAX_ITER = 100  # the selection solver: generous, so a query is kept on its merits
PAPER_NAIVE_S_PER_OCP = 2.4 / 50  # the paper's reference implementation: 2.4 s for 50 OCPs
TARGET_MEDIAN_MS = 3.0
TARGET_SPEEDUP = 15.0


@dataclass
class Selection:
    queries: np.ndarray  # [N, 5] feasible queries
    draws: int  # grid points drawn (distinct, inside the annulus)
    rejected_outside: int  # draws snapped outside the annulus, redrawn without solving
    duplicates: int  # draws equal to an earlier one, redrawn without solving
    solved: int  # OCPs solved to select the queries
    wall_s: float


def _arc_endpoint(length: float, thetaf: float) -> tuple[float, float]:
    """End point of a circular arc from the origin (heading 0) of the given length turning by thetaf."""
    if abs(thetaf) < 1e-9:
        return length, 0.0
    radius = length / thetaf
    return radius * np.sin(thetaf), radius * (1.0 - np.cos(thetaf))


def draw_query(rng: np.random.Generator, grid: SamplingGrid) -> np.ndarray | None:
    """One random grid point of the SPEC domain, biased toward plausible end points.

    v0 is uniform over the grid; delta0 uniform over the values with an admissible initial lateral
    acceleration (v0^2 tan|delta0| / l <= a_max_lat); thetaf uniform over the grid values inside the
    (relaxed, sound) reachable heading interval of ``mp_rbfn.training.dataset.domain.heading_bounds``; (xf, yf) the end
    of a circular arc turning by thetaf with a length uniform in [r_min, r_max], jittered and snapped to
    the 3 m x 1 m grid. Returns None when the snapped point falls outside the annulus.
    """
    v0 = float(rng.choice(grid.v0_values()))
    d0s = grid.delta0_values()
    lateral = v0**2 * np.tan(np.abs(d0s)) / VEHICLE.wheelbase_m
    delta0 = float(rng.choice(d0s[lateral <= VEHICLE.a_max_lat_m_s2 + 1e-9]))
    theta_lo, theta_hi = heading_bounds(v0, delta0, VEHICLE)
    thetas = grid.thetaf_values()
    reachable = thetas[(thetas >= theta_lo) & (thetas <= theta_hi)]
    if reachable.size == 0:
        return None
    thetaf = float(rng.choice(reachable))
    r_lo, r_hi = float(r_min(v0, VEHICLE)), float(r_max(v0, VEHICLE))
    length = float(rng.uniform(max(r_lo, 1.0), r_hi))
    x_arc, y_arc = _arc_endpoint(length, thetaf)
    x_arc += rng.normal(0.0, 0.05 * length)
    y_arc += rng.normal(0.0, 0.05 * length)
    xf = grid.xf_step * round(x_arc / grid.xf_step)
    yf = grid.yf_step * round(y_arc / grid.yf_step)
    radius = float(np.hypot(xf, yf))
    if not r_lo - 1e-9 <= radius <= r_hi + 1e-9:
        return None
    return np.array([v0, delta0, xf, yf, thetaf])


def select_queries(n: int, seed: int, max_draws: int) -> Selection:
    """The first n feasible queries (fatrop, max_iter 100, cold start) of a seeded draw sequence."""
    grid = SamplingGrid()
    rng = np.random.default_rng(seed)
    ocp = JerkOptimalOcp("fatrop", max_iter=SELECTION_MAX_ITER)
    seen: set[tuple[float, ...]] = set()
    kept: list[np.ndarray] = []
    outside = duplicates = draws = 0
    t0 = time.perf_counter()
    while len(kept) < n and draws < max_draws:
        query = draw_query(rng, grid)
        if query is None:
            outside += 1
            continue
        key = tuple(np.round(query, 6).tolist())
        if key in seen:
            duplicates += 1
            continue
        seen.add(key)
        draws += 1
        if ocp.solve(query).feasible:
            kept.append(query)
    queries = np.array(kept).reshape(-1, 5)
    return Selection(queries, draws, outside, duplicates, draws, time.perf_counter() - t0)


@dataclass(frozen=True)
class NaiveResult:
    states: np.ndarray  # [31, 6] OCP order
    feasible: bool
    success: bool
    iterations: int
    constraint_violation: float
    cost: float
    build_s: float  # Opti model assembly (variables, constraints, objective, solver choice)
    total_s: float  # build + solve (Opti creates the nlpsol inside solve())

    def trajectory(self) -> np.ndarray:
        return self.states[:, OCP_TO_SERVED]


# mp_rbfn.training.ocp's helpers are annotated for SX but are generic CasADi expressions: they build MX too.
_heun_step_mx = cast(Callable[..., ca.MX], heun_step)
_stage_cost_mx = cast(Callable[..., ca.MX], stage_cost)
_gg_ellipse_mx = cast(Callable[..., ca.MX], gg_ellipse)


def naive_solve(query: np.ndarray, guess_states: np.ndarray, guess_controls: np.ndarray) -> NaiveResult:
    """Build and solve the SPEC OCP from scratch with ``casadi.Opti`` and IPOPT.

    The same model as ``mp_rbfn.training.ocp`` (its symbolic helpers work on Opti's MX as well): states [6, 31],
    controls [2, 30], Heun steps, every bound and the g-g ellipse at every node as Opti constraints,
    boundary conditions as equality constraints. ``guess_*`` is the initial guess ([31, 6], [30, 2]).
    """
    veh = VEHICLE
    v0, delta0, xf, yf, thetaf = (float(q) for q in query)
    t0 = time.perf_counter()
    opti = ca.Opti()
    xs = opti.variable(NX, N_NODES)
    us = opti.variable(NU, N_INTERVALS)
    cost = ca.MX(0)
    for k in range(N_INTERVALS):
        opti.subject_to(xs[:, k + 1] == _heun_step_mx(xs[:, k], us[:, k], veh))
        cost = cost + _stage_cost_mx(xs[:, k], us[:, k], veh)
    for k in range(N_NODES):
        opti.subject_to(_gg_ellipse_mx(xs[:, k], veh) <= 1.0)
    opti.subject_to(opti.bounded(-veh.delta_max_rad, xs[IDELTA, :], veh.delta_max_rad))
    opti.subject_to(opti.bounded(veh.v_min_m_s, xs[IV, :], veh.v_max_m_s))
    opti.subject_to(xs[IA, :] >= veh.a_min_m_s2)
    opti.subject_to(opti.bounded(-veh.j_long_max_m_s3, us[IJ, :], veh.j_long_max_m_s3))
    opti.subject_to(opti.bounded(-veh.v_delta_max_rad_s, us[IVDELTA, :], veh.v_delta_max_rad_s))
    for idx, value in ((IX, 0.0), (IY, 0.0), (ITHETA, 0.0), (IV, v0), (IDELTA, delta0)):
        opti.subject_to(xs[idx, 0] == value)
    for idx, value in ((IX, xf), (IY, yf), (ITHETA, thetaf), (IDELTA, 0.0), (IA, 0.0)):
        opti.subject_to(xs[idx, -1] == value)
    opti.minimize(cost)
    opti.set_initial(xs, guess_states.T)
    opti.set_initial(us, guess_controls.T)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    build_s = time.perf_counter() - t0
    # Not converged raises; the values below then come from opti.debug and the query counts as infeasible.
    with contextlib.suppress(RuntimeError):
        opti.solve()
    total_s = time.perf_counter() - t0
    dbg = opti.debug
    stats = dbg.stats()
    g = np.atleast_1d(np.asarray(dbg.value(opti.g), dtype=float)).ravel()
    lbg = np.atleast_1d(np.asarray(dbg.value(opti.lbg), dtype=float)).ravel()
    ubg = np.atleast_1d(np.asarray(dbg.value(opti.ubg), dtype=float)).ravel()
    violation = float(max(np.maximum(lbg - g, 0.0).max(initial=0.0), np.maximum(g - ubg, 0.0).max(initial=0.0)))
    success = bool(stats.get("success", False))
    return NaiveResult(
        states=np.asarray(dbg.value(xs), dtype=float).T,
        feasible=success and violation < FEASIBILITY_TOL,
        success=success,
        iterations=int(stats.get("iter_count", -1)),
        constraint_violation=violation,
        cost=float(dbg.value(opti.f)),
        build_s=build_s,
        total_s=total_s,
    )


@dataclass
class MethodStats:
    name: str
    wall_s: list[float] = field(default_factory=list)  # per query, the full call
    solver_s: list[float] = field(default_factory=list)  # per query, the solver alone (where known)
    cpu_s: list[float] = field(default_factory=list)  # per query, process CPU time of the full call
    feasible: list[bool] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    trajectories: list[np.ndarray] = field(default_factory=list)
    costs: list[float] = field(default_factory=list)
    build_s: float = float("nan")  # one-off build (ours) or mean per-query build (naive)

    def feasible_wall_ms(self) -> np.ndarray:
        return 1e3 * np.array([w for w, f in zip(self.wall_s, self.feasible, strict=True) if f])

    def median_ms(self) -> float:
        ms = self.feasible_wall_ms()
        return float(np.median(ms)) if ms.size else float("nan")

    def p90_ms(self) -> float:
        ms = self.feasible_wall_ms()
        return float(np.percentile(ms, 90)) if ms.size else float("nan")

    def median_cpu_ms(self) -> float:
        ms = [1e3 * s for s, f in zip(self.cpu_s, self.feasible, strict=True) if f]
        return float(np.median(ms)) if ms else float("nan")

    def median_solver_ms(self) -> float:
        ms = [1e3 * s for s, f in zip(self.solver_s, self.feasible, strict=True) if f]
        return float(np.median(ms)) if ms else float("nan")


@dataclass
class Comparison:
    """Differences of a method's solutions to a reference, over queries feasible in both."""

    n_both: int
    max_abs_traj: float
    median_max_abs_traj: float
    worst_query: np.ndarray | None
    max_rel_cost: float


def compare(method: MethodStats, ref: MethodStats, queries: np.ndarray) -> Comparison:
    diffs: list[float] = []
    rel_costs: list[float] = []
    idx: list[int] = []
    for i, (fa, fb) in enumerate(zip(method.feasible, ref.feasible, strict=True)):
        if fa and fb:
            diffs.append(float(np.abs(method.trajectories[i] - ref.trajectories[i]).max()))
            denom = max(abs(ref.costs[i]), 1e-9)
            rel_costs.append(abs(method.costs[i] - ref.costs[i]) / denom)
            idx.append(i)
    if not diffs:
        return Comparison(0, float("nan"), float("nan"), None, float("nan"))
    worst = int(np.argmax(diffs))
    return Comparison(len(diffs), max(diffs), float(np.median(diffs)), queries[idx[worst]], max(rel_costs))


def time_solvers(queries: np.ndarray, max_iter: int) -> dict[str, MethodStats]:
    """Per query, in turn: naive (fresh Opti + IPOPT), ours fatrop, ours IPOPT; all cold-started."""
    results: dict[str, MethodStats] = {}
    ours: dict[str, JerkOptimalOcp] = {}
    for solver in ("fatrop", "ipopt"):
        t0 = time.perf_counter()
        ours[solver] = JerkOptimalOcp(solver, max_iter=max_iter)
        stats = MethodStats(f"ours-{solver}")
        stats.build_s = time.perf_counter() - t0
        results[solver] = stats
    naive = MethodStats("naive")
    results["naive"] = naive
    guesser = ours["fatrop"]

    def guess(query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lbx, ubx = guesser.bounds(query)
        w0 = np.clip(guesser.initial_guess(query), lbx, ubx)  # the guess our solve() starts from
        return w0[guesser.state_index], w0[guesser.control_index]

    # Warm-up (untimed): loads the solver plugins and touches every code path once.
    naive_solve(queries[0], *guess(queries[0]))
    for ocp in ours.values():
        ocp.solve(queries[0])

    naive_build: list[float] = []
    for i, query in enumerate(queries):
        c0 = time.process_time()
        res = naive_solve(query, *guess(query))
        naive.cpu_s.append(time.process_time() - c0)
        naive.wall_s.append(res.total_s)
        naive.solver_s.append(res.total_s - res.build_s)
        naive_build.append(res.build_s)
        naive.feasible.append(res.feasible)
        naive.iterations.append(res.iterations)
        naive.trajectories.append(res.trajectory())
        naive.costs.append(res.cost)
        for solver, ocp in ours.items():
            c0, t0 = time.process_time(), time.perf_counter()
            sol = ocp.solve(query)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            st = results[solver]
            st.wall_s.append(wall)
            st.cpu_s.append(cpu)
            st.solver_s.append(sol.solve_time_s)
            st.feasible.append(sol.feasible)
            st.iterations.append(sol.iterations)
            st.trajectories.append(sol.trajectory())
            st.costs.append(sol.cost)
        if (i + 1) % 50 == 0 or i + 1 == len(queries):
            common.log(f"  timed {i + 1}/{len(queries)} queries")
    naive.build_s = float(np.mean(naive_build))
    return results


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_ocp.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--n-queries", type=int, default=200, help="feasible queries to time (--quick: 5)")
    p.add_argument("--max-iter", type=int, default=DEFAULT_MAX_ITER, help="max_iter of the timed JerkOptimalOcp")
    p.add_argument("--max-draws", type=int, default=20000, help="give up selecting after this many solved draws")
    args = p.parse_args(argv)
    n_wanted = 5 if args.quick else args.n_queries
    common.log(f"selecting {n_wanted} feasible queries (seed {args.seed}) ...")
    sel = select_queries(n_wanted, args.seed, args.max_draws)
    q, n = sel.queries, len(sel.queries)
    if n == 0:
        common.log("no feasible query found")
        return 1
    common.log("timing naive Opti + IPOPT, ours fatrop, ours IPOPT (interleaved) ...")
    results = time_solvers(q, args.max_iter)
    naive = results["naive"]
    cmp = {k: compare(results[k], naive, q) for k in ("fatrop", "ipopt")}
    vs = compare(results["fatrop"], results["ipopt"], q)
    speedup = {k: naive.median_ms() / results[k].median_ms() for k in ("fatrop", "ipopt")}

    lines = common.header(argv, args.quick, ["casadi"])
    lines += [
        f"{n} feasible queries (seed {args.seed}) from {sel.draws} distinct grid points drawn and solved (fatrop, "
        f"max_iter {SELECTION_MAX_ITER}, cold start; {n / max(sel.draws, 1):.0%} feasible; {sel.rejected_outside} "
        f"draws outside the annulus and {sel.duplicates} duplicates redrawn unsolved; {sel.wall_s:.1f} s). Spread: "
        f"v0 {q[:, 0].min():g}..{q[:, 0].max():g} m/s, delta0 {q[:, 1].min():+.1f}..{q[:, 1].max():+.1f} rad, "
        f"thetaf {q[:, 4].min():+.2f}..{q[:, 4].max():+.2f} rad, path radius "
        f"{np.hypot(q[:, 2], q[:, 3]).min():.1f}..{np.hypot(q[:, 2], q[:, 3]).max():.1f} m.",
        "",
        f"Ours: max_iter {args.max_iter}. Medians and p90 over the feasible solves, ms; Δ traj: max |Δ| over the "
        "31 x 5 served samples against naive, over the queries feasible in both.",
        "",
    ]
    naive_row = ["naive Opti + IPOPT", f"{1e3 * naive.build_s:.0f} ms per query (in the time)",
                 common.fmt(naive.median_ms(), 1), common.fmt(naive.p90_ms(), 1), common.fmt(naive.median_cpu_ms(), 1),
                 common.fmt(naive.median_solver_ms(), 1), f"{np.median(naive.iterations):.0f}",
                 f"{sum(naive.feasible)}/{n}", "—", "—", "—", "1"]  # fmt: skip
    rows = [naive_row] + [
        [
            f"ours {k}",
            f"{st.build_s:.2f} s",
            common.fmt(st.median_ms()),
            common.fmt(st.p90_ms()),
            common.fmt(st.median_cpu_ms()),
            common.fmt(st.median_solver_ms()),
            f"{np.median(st.iterations):.0f}",
            f"{sum(st.feasible)}/{n}",
            f"{cmp[k].max_abs_traj:.1e}",
            f"{cmp[k].median_max_abs_traj:.1e}",
            f"{cmp[k].max_rel_cost:.1e}",
            f"{speedup[k]:.1f}x",
        ]
        for k, st in ((k, results[k]) for k in ("fatrop", "ipopt"))
    ]
    head = ["method", "build (one-off)", "median ms", "p90 ms", "CPU median ms", "solver-only median ms",
            "median iters", "feasible", "max abs Δ traj vs naive", "median of per-query max Δ", "max rel. cost Δ",
            "speed ratio naive/ours"]  # fmt: skip
    lines += common.table(head, rows)
    fatrop_ms = results["fatrop"].median_ms()
    lines += [
        "",
        f"Ours fatrop vs ours IPOPT: max abs Δ traj {vs.max_abs_traj:.1e} (median {vs.median_max_abs_traj:.1e}) over "
        f"{vs.n_both} queries; max rel. cost Δ {vs.max_rel_cost:.1e}.",
        f"Target: median <= {TARGET_MEDIAN_MS:g} ms per feasible solve (ours fatrop): {fatrop_ms:.2f} ms "
        + ("(met)" if fatrop_ms <= TARGET_MEDIAN_MS else "(**not met**)")
        + f"; >= {TARGET_SPEEDUP:g}x faster than naive: {speedup['fatrop']:.1f}x "
        + ("(met)." if speedup["fatrop"] >= TARGET_SPEEDUP else "(**not met**)."),
    ]
    return common.finish(args, "bench_ocp", lines)


if __name__ == "__main__":
    sys.exit(main())
