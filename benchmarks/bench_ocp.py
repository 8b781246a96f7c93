"""Benchmark of the jerk-optimal OCP solvers and of dataset generation (SPEC "The optimal control problem").

One run measures, side by side on this machine:

1. a deterministic (seeded) set of N feasible queries spread over the SPEC sampling domain;
2. a naive baseline that builds a fresh ``casadi.Opti`` per query and solves it with IPOPT, the way the
   paper's reference implementation did (it reported 2.4 s for 50 OCPs);
3. our ``mp_rbfn.training.ocp.JerkOptimalOcp`` (built once) with fatrop and with IPOPT: time per solve, feasible
   count, the largest trajectory difference to the naive solution and the speed ratio naive / ours;
4. dataset throughput of ``mp_rbfn.training.dataset.generate.generate`` on a fixed slice of the grid, and a
   projection of the time to generate the whole grid;
5. a markdown report, printed and optionally written into ``docs/benchmarks.md``.

Run from the repository root::

    .venv/bin/python benchmarks/bench_ocp.py --out-md docs/benchmarks.md
    .venv/bin/python benchmarks/bench_ocp.py --quick          # a tiny smoke run, a few seconds
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import os
import platform
import re
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import casadi as ca
import numpy as np

from mp_rbfn.kernel.contract import N_NODES, OCP_TO_SERVED, VEHICLE, SamplingGrid, r_max, r_min
from mp_rbfn.training.dataset.domain import heading_bounds
from mp_rbfn.training.dataset.generate import GeneratorSettings, RunSummary, generate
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

SECTION_HEADING = "## OCP solver and dataset generation"
SELECTION_MAX_ITER = 100  # the selection solver: generous, so a query is kept on its merits
GRID_FEASIBLE_MPS = 2.6e6  # SPEC "The sampling domain": about 2.6 million feasible grid points
PAPER_NAIVE_S_PER_OCP = 2.4 / 50  # the paper's reference implementation: 2.4 s for 50 OCPs

# Targets (value, comparison) stated in the report.
TARGET_MEDIAN_MS = 3.0
TARGET_SPEEDUP = 15.0
TARGET_MPS_PER_S = 250.0
TARGET_GRID_HOURS = 3.0

# The dataset slice: full run about 1-3 min on 2 workers; quick run a few seconds.
FULL_SLICE = GeneratorSettings(v0_range=(10.0, 12.0), delta0_range=(-0.1, 0.1))
QUICK_SLICE = GeneratorSettings(v0_range=(4.0, 4.0), delta0_range=(0.0, 0.0), thetaf_range=(-0.16, 0.16))


# ----------------------------------------------------------------------------------------------
# 1. Query selection
# ----------------------------------------------------------------------------------------------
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
    theta_lo, theta_hi = heading_bounds(v0, delta0)
    thetas = grid.thetaf_values()
    reachable = thetas[(thetas >= theta_lo) & (thetas <= theta_hi)]
    if reachable.size == 0:
        return None
    thetaf = float(rng.choice(reachable))
    r_lo, r_hi = float(r_min(v0)), float(r_max(v0))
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


# ----------------------------------------------------------------------------------------------
# 2. Naive baseline: a fresh Opti per query
# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
# 3. Side-by-side solver timing
# ----------------------------------------------------------------------------------------------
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


def time_solvers(queries: np.ndarray, max_iter: int, log: Callable[[str], None]) -> dict[str, MethodStats]:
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
            log(f"  timed {i + 1}/{len(queries)} queries")
    naive.build_s = float(np.mean(naive_build))
    return results


# ----------------------------------------------------------------------------------------------
# 4. Dataset throughput
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Throughput:
    settings: GeneratorSettings
    workers: int
    tasks: int
    feasible: int
    infeasible: int
    attempted: int
    wall_s: float
    solve_s: float
    worker_cpu_s: float  # user + system CPU time of the worker processes
    load_before: tuple[float, float, float]  # os.getloadavg() before and after the run
    load_after: tuple[float, float, float]

    @property
    def feasible_per_s(self) -> float:
        return self.feasible / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def cpu_utilisation(self) -> float:
        """Share of the workers' wall-clock slots they spent on a CPU (< 1: waiting, e.g. for a busy core)."""
        return self.worker_cpu_s / (self.wall_s * self.workers) if self.wall_s > 0 else float("nan")

    @property
    def feasible_per_cpu_s(self) -> float:
        return self.feasible / self.worker_cpu_s if self.worker_cpu_s > 0 else float("nan")

    @property
    def dedicated_feasible_per_s(self) -> float:
        """Full-occupancy estimate: the CPU-time rate times the worker count, i.e. every worker busy on its own
        core all the time (no waiting for a core, no idle tail once fewer tasks than workers remain)."""
        return self.feasible_per_cpu_s * self.workers

    @property
    def dedicated_grid_hours(self) -> float:
        return GRID_FEASIBLE_MPS / self.dedicated_feasible_per_s / 3600.0

    @property
    def infeasible_per_feasible(self) -> float:
        return self.infeasible / self.feasible if self.feasible else float("nan")

    @property
    def grid_hours(self) -> float:
        return GRID_FEASIBLE_MPS / self.feasible_per_s / 3600.0


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def measure_throughput(settings: GeneratorSettings, workers: int) -> Throughput:
    """One generation run; the worker processes' CPU time is read from RUSAGE_CHILDREN after the pool exits."""
    load_before = os.getloadavg()
    cpu0 = _children_cpu_s()
    with tempfile.TemporaryDirectory(prefix="bench-ocp-") as tmp:
        summary: RunSummary = generate(Path(tmp) / "dataset", settings, workers=workers)
    worker_cpu = _children_cpu_s() - cpu0
    c = summary.counts
    return Throughput(
        settings=settings,
        workers=workers,
        tasks=summary.tasks_run,
        feasible=c.feasible,
        infeasible=c.infeasible,
        attempted=c.attempted,
        wall_s=summary.wall_time_s,
        solve_s=c.solve_time_s,
        worker_cpu_s=worker_cpu,
        load_before=load_before,
        load_after=os.getloadavg(),
    )


# ----------------------------------------------------------------------------------------------
# 5. Report
# ----------------------------------------------------------------------------------------------
def machine_info() -> dict[str, str]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        nproc = subprocess.run(["nproc"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        nproc = str(os.cpu_count())
    return {
        "nproc": nproc,
        "cpu": cpu,
        "python": platform.python_version(),
        "casadi": str(getattr(ca, "__version__", "unknown")),
        "numpy": np.__version__,
        "load_start": f"{os.getloadavg()[0]:.2f}",
        "os": f"{platform.system()} {platform.release()} {platform.machine()}",
    }


def utc_date() -> str:
    try:
        return subprocess.run(["date", "-u"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return dt.datetime.now(dt.UTC).strftime("%a %b %d %H:%M:%S UTC %Y")


def command_line(argv: Sequence[str]) -> str:
    exe = sys.executable
    rel = os.path.relpath(exe)
    script = os.path.relpath(sys.argv[0]) if sys.argv and sys.argv[0] else "benchmarks/bench_ocp.py"
    return shlex.join([rel if not rel.startswith("..") else exe, script, *argv])


def _fmt(value: float, digits: int = 2) -> str:
    return "n/a" if not np.isfinite(value) else f"{value:.{digits}f}"


def _met(ok: bool) -> str:
    return "met" if ok else "**not met**"


def _range(lo_hi: tuple[float, float]) -> str:
    lo, hi = lo_hi
    return f"{lo:g}" if lo == hi else f"{lo:g}..{hi:g}"


def render_report(
    args: argparse.Namespace,
    argv: Sequence[str],
    selection: Selection,
    results: dict[str, MethodStats],
    comparisons: dict[str, Comparison],
    throughput: Throughput,
    date: str,
    machine: dict[str, str],
) -> str:
    naive, fatrop, ipopt = results["naive"], results["fatrop"], results["ipopt"]
    n = len(selection.queries)
    speedup = {k: naive.median_ms() / results[k].median_ms() for k in ("fatrop", "ipopt")}
    tp = throughput
    q = selection.queries
    lines: list[str] = [
        SECTION_HEADING,
        "",
        f"- Command: `{command_line(argv)}`"
        + (" (quick mode: tiny sizes, figures not meaningful)" if args.quick else ""),
        f"- Date: {date}",
        f"- Machine: {machine['nproc']} CPUs ({machine['cpu']}), {machine['os']}; "
        f"Python {machine['python']}, CasADi {machine['casadi']}, NumPy {machine['numpy']}",
        "- Timings are wall-clock on a shared machine (another process may use a core at times), so they are noisy; "
        f"1-min load average at the start {machine['load_start']}. CPU-time figures are given beside them.",
        "",
        "### Queries",
        "",
        f"{n} feasible queries (seed {args.seed}) from {selection.draws} distinct grid points drawn and solved "
        f"(fatrop, max_iter {SELECTION_MAX_ITER}, cold start; {n / max(selection.draws, 1):.0%} feasible; "
        f"{selection.rejected_outside} draws outside the annulus and {selection.duplicates} duplicates redrawn "
        f"unsolved; {selection.wall_s:.1f} s). Draw: v0 uniform on the grid, delta0 uniform over the admissible "
        "initial steering, thetaf uniform over the grid values inside "
        "`mp_rbfn.training.dataset.domain.heading_bounds`, (xf, yf) "
        "a jittered circular-arc end point of length uniform in [r_min, r_max], snapped to the 3 m x 1 m grid.",
        "",
        f"Spread: v0 {q[:, 0].min():g}..{q[:, 0].max():g} m/s ({np.unique(q[:, 0]).size} distinct values), "
        f"delta0 {q[:, 1].min():+.1f}..{q[:, 1].max():+.1f} rad, thetaf {q[:, 4].min():+.2f}..{q[:, 4].max():+.2f} rad "
        f"({np.unique(q[:, 4]).size} distinct values, {np.mean(np.abs(q[:, 4]) >= 0.8):.0%} with |thetaf| >= 0.8), "
        f"path radius {np.hypot(q[:, 2], q[:, 3]).min():.1f}..{np.hypot(q[:, 2], q[:, 3]).max():.1f} m.",
        "",
        "### OCP solve time (cold start, per query)",
        "",
        "Naive: a fresh `casadi.Opti` per query (same model, same initial guess as ours, every bound and "
        "boundary condition an Opti constraint), IPOPT with default options and print_level 0; its time is "
        "build + solve, as in the paper's reference implementation (2.4 s / 50 OCPs = "
        f"{1e3 * PAPER_NAIVE_S_PER_OCP:.0f} ms per OCP on their machine). Ours: `JerkOptimalOcp` built once "
        f"(max_iter {args.max_iter}), time of the whole `solve()` call. Medians and p90 are over the feasible solves; "
        "the three methods ran interleaved query by query. Trajectory differences are max |Δ| over the 31 x 5 "
        "served samples (m, m/s, rad), over the queries feasible in both.",
        "",
        "| method | build (one-off) | median ms | p90 ms | CPU median ms | solver-only median ms | median iters "
        "| feasible | max abs Δ traj vs naive | median of per-query max Δ | max rel. cost Δ | speed ratio naive/ours |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        f"| naive Opti + IPOPT | {1e3 * naive.build_s:.0f} ms per query (in the time) | {_fmt(naive.median_ms(), 1)} "
        f"| {_fmt(naive.p90_ms(), 1)} | {_fmt(naive.median_cpu_ms(), 1)} "
        f"| {_fmt(naive.median_solver_ms(), 1)} (nlpsol creation + IPOPT) "
        f"| {np.median(naive.iterations):.0f} | {sum(naive.feasible)}/{n} | — | — | — | 1 |",
    ]
    for key, st in (("fatrop", fatrop), ("ipopt", ipopt)):
        c = comparisons[key]
        lines.append(
            f"| ours {key} | {st.build_s:.2f} s | {_fmt(st.median_ms())} | {_fmt(st.p90_ms())} "
            f"| {_fmt(st.median_cpu_ms())} | {_fmt(st.median_solver_ms())} | {np.median(st.iterations):.0f} "
            f"| {sum(st.feasible)}/{n} "
            f"| {c.max_abs_traj:.1e} | {c.median_max_abs_traj:.1e} | {c.max_rel_cost:.1e} | {speedup[key]:.1f}x |"
        )
    c_fi = comparisons["fatrop-vs-ipopt"]
    lines += [
        "",
        f"Ours fatrop vs ours IPOPT: max abs Δ traj {c_fi.max_abs_traj:.1e} (median {c_fi.median_max_abs_traj:.1e}) "
        f"over {c_fi.n_both} queries; max rel. cost Δ {c_fi.max_rel_cost:.1e}.",
    ]
    for key in ("fatrop", "ipopt", "fatrop-vs-ipopt"):
        c = comparisons[key]
        if c.worst_query is not None and c.max_abs_traj > 1e-3:
            lines.append(f"Largest Δ ({key}) at query {np.array2string(c.worst_query, precision=2)}.")
    only = {
        k: int(sum(f and not nf for f, nf in zip(results[k].feasible, naive.feasible, strict=True)))
        for k in ("fatrop", "ipopt")
    }
    lines.append(
        f"Queries feasible for ours but not for naive: fatrop {only['fatrop']}, ipopt {only['ipopt']}; "
        f"feasible for naive but not ours: fatrop "
        f"{int(sum(nf and not f for f, nf in zip(fatrop.feasible, naive.feasible, strict=True)))}, ipopt "
        f"{int(sum(nf and not f for f, nf in zip(ipopt.feasible, naive.feasible, strict=True)))}."
    )
    s = tp.settings
    lines += [
        "",
        "### Dataset generation throughput",
        "",
        f"`mp_rbfn.training.dataset.generate.generate` on the slice v0 {_range(s.v0_range)} m/s, "
        f"delta0 {_range(s.delta0_range)} rad, "
        f"thetaf {_range(s.thetaf_range)} rad ({tp.tasks} tasks, solver {s.solver}, max_iter {s.max_iter}), "
        f"{tp.workers} worker processes, into a temporary directory.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| feasible MPs | {tp.feasible} |",
        f"| infeasible solves | {tp.infeasible} ({_fmt(tp.infeasible_per_feasible)} per feasible MP) |",
        f"| wall time | {tp.wall_s:.1f} s |",
        f"| feasible MPs per second ({tp.workers} workers) | {_fmt(tp.feasible_per_s, 1)} "
        f"({_fmt(tp.feasible_per_s / tp.workers, 1)} per worker) |",
        f"| mean solver time per attempted solve (warm-started) | {_fmt(1e3 * tp.solve_s / max(tp.attempted, 1))} ms |",
        f"| projected whole grid ({GRID_FEASIBLE_MPS / 1e6:.1f} M feasible MPs) | {_fmt(tp.grid_hours, 1)} h |",
        f"| worker CPU time (user + sys) | {tp.worker_cpu_s:.1f} s ({tp.cpu_utilisation:.0%} of {tp.workers} x wall) |",
        f"| load average (1 min) before / after | {tp.load_before[0]:.2f} / {tp.load_after[0]:.2f} |",
        f"| feasible MPs per worker CPU second | {_fmt(tp.feasible_per_cpu_s, 1)} |",
        f"| full-occupancy estimate on {tp.workers} cores (CPU-time rate x {tp.workers}) "
        f"| {_fmt(tp.dedicated_feasible_per_s, 1)} /s, whole grid {_fmt(tp.dedicated_grid_hours, 1)} h |",
        "",
        f"Projection assumption: the whole grid has about {GRID_FEASIBLE_MPS / 1e6:.1f} M feasible MPs (SPEC) and is "
        f"generated at this slice's rate of feasible MPs per second with the same {tp.workers} workers, i.e. the "
        "infeasible-per-feasible ratio and the cost per solve of this slice hold over the grid. The full-occupancy "
        "estimate removes the time the workers spent not computing: waiting for a core (other processes on this "
        "machine) and idling in the slice's tail once fewer tasks than workers remain (negligible for the ~600 tasks "
        "of the whole grid). CPU time itself still carries some contention (shared caches), so it is no upper bound.",
        "",
        "### Targets",
        "",
        "| target | measured | status |",
        "|---|---|---|",
        f"| median <= {TARGET_MEDIAN_MS:g} ms per feasible solve (ours fatrop) | {_fmt(fatrop.median_ms())} ms "
        f"| {_met(fatrop.median_ms() <= TARGET_MEDIAN_MS)} |",
        f"| >= {TARGET_SPEEDUP:g}x faster than naive (ours fatrop, medians) | {_fmt(speedup['fatrop'], 1)}x "
        f"| {_met(speedup['fatrop'] >= TARGET_SPEEDUP)} |",
        f"| >= {TARGET_MPS_PER_S:g} feasible MPs/s on 2 cores | {_fmt(tp.feasible_per_s, 1)} /s on {tp.workers} "
        f"workers (full-occupancy estimate {_fmt(tp.dedicated_feasible_per_s, 1)} /s) "
        f"| {_met(tp.feasible_per_s >= TARGET_MPS_PER_S and tp.workers <= 2)} "
        f"(estimate: {_met(tp.dedicated_feasible_per_s >= TARGET_MPS_PER_S and tp.workers <= 2)}) |",
        f"| whole grid < {TARGET_GRID_HOURS:g} h | {_fmt(tp.grid_hours, 1)} h "
        f"(full-occupancy estimate {_fmt(tp.dedicated_grid_hours, 1)} h) | {_met(tp.grid_hours < TARGET_GRID_HOURS)} "
        f"(estimate: {_met(tp.dedicated_grid_hours < TARGET_GRID_HOURS)}) |",
        "",
    ]
    return "\n".join(lines)


def write_section(path: Path, section: str) -> None:
    """Replace the section under SECTION_HEADING (up to the next '## ' heading) or append it."""
    section = section.rstrip("\n") + "\n"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("# Benchmarks\n\n" + section)
        return
    text = path.read_text()
    pattern = re.compile(rf"^{re.escape(SECTION_HEADING)}[ \t]*$.*?(?=^## |\Z)", re.MULTILINE | re.DOTALL)
    if pattern.search(text):
        new = pattern.sub(lambda _: section + "\n", text, count=1).rstrip("\n") + "\n"
    else:
        new = text.rstrip("\n") + "\n\n" + section
    path.write_text(new)


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------
def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="bench_ocp.py",
        description=(
            "Benchmark the jerk-optimal OCP: a naive per-query casadi.Opti + IPOPT baseline against our "
            "build-once JerkOptimalOcp (fatrop and IPOPT) on N seeded feasible queries, then dataset "
            "generation throughput on a fixed grid slice with a whole-grid projection. Prints a markdown "
            "report; --out-md writes it into a markdown file under '" + SECTION_HEADING + "'."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        epilog="Example: .venv/bin/python benchmarks/bench_ocp.py --out-md docs/benchmarks.md",
    )
    parser.add_argument("--n-queries", type=int, default=200, help="number of feasible queries to time")
    parser.add_argument("--seed", type=int, default=0, help="seed of the query draw")
    parser.add_argument("--workers", type=int, default=2, help="worker processes for the dataset throughput run")
    parser.add_argument(
        "--max-iter",
        type=int,
        default=DEFAULT_MAX_ITER,
        help="max_iter of the timed JerkOptimalOcp instances (the generator's default); selection always uses "
        f"{SELECTION_MAX_ITER}",
    )
    parser.add_argument(
        "--max-draws", type=int, default=20000, help="give up selecting queries after this many solved draws"
    )
    parser.add_argument(
        "--quick", action="store_true", help="tiny smoke run: 10 queries and a one-task dataset slice (seconds)"
    )
    parser.add_argument(
        "--out-md",
        type=Path,
        default=None,
        metavar="PATH",
        help="markdown file to write the report into (section replaced if present, appended otherwise; "
        "file created if missing)",
    )
    args = parser.parse_args(argv)
    if args.quick and args.n_queries == parser.get_default("n_queries"):
        args.n_queries = 10
    if args.n_queries < 1:
        parser.error("--n-queries must be >= 1")
    if args.workers < 1:
        parser.error("--workers must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    date, machine = utc_date(), machine_info()
    log(f"[1/4] selecting {args.n_queries} feasible queries (seed {args.seed}) ...")
    selection = select_queries(args.n_queries, args.seed, args.max_draws)
    n = len(selection.queries)
    log(
        f"  {n} feasible from {selection.draws} drawn and solved ({n / max(selection.draws, 1):.0%}); "
        f"{selection.rejected_outside} outside the annulus, {selection.duplicates} duplicates; "
        f"{selection.wall_s:.1f} s"
    )
    if n == 0:
        log("no feasible query found; giving up")
        return 1
    log("[2-3/4] timing naive Opti + IPOPT, ours fatrop, ours IPOPT (interleaved) ...")
    results = time_solvers(selection.queries, args.max_iter, log)
    comparisons = {
        "fatrop": compare(results["fatrop"], results["naive"], selection.queries),
        "ipopt": compare(results["ipopt"], results["naive"], selection.queries),
        "fatrop-vs-ipopt": compare(results["fatrop"], results["ipopt"], selection.queries),
    }
    for key in ("naive", "fatrop", "ipopt"):
        st = results[key]
        log(
            f"  {st.name}: median {st.median_ms():.2f} ms (CPU {st.median_cpu_ms():.2f}), p90 {st.p90_ms():.2f} ms, "
            f"feasible {sum(st.feasible)}/{n}"
        )
    slice_settings = QUICK_SLICE if args.quick else FULL_SLICE
    log(f"[4/4] dataset throughput on {len(slice_settings.tasks())} tasks with {args.workers} workers ...")
    throughput = measure_throughput(slice_settings, args.workers)
    log(
        f"  {throughput.feasible} feasible MPs in {throughput.wall_s:.1f} s = {throughput.feasible_per_s:.1f} /s "
        f"(workers on CPU {throughput.cpu_utilisation:.0%}; full-occupancy estimate "
        f"{throughput.dedicated_feasible_per_s:.1f} /s)"
    )
    report = render_report(args, argv, selection, results, comparisons, throughput, date, machine)
    print(report)
    if args.out_md is not None:
        write_section(args.out_md, report)
        log(f"wrote section '{SECTION_HEADING}' to {args.out_md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
