"""``mp-rbfn solve`` and ``mp-rbfn generate``: argument parsing and output only; the work is elsewhere."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.flags import add_flags, from_args
from mp_rbfn.kernel.contract import OCP_CONTROL_ORDER, OCP_STATE_ORDER, STATE_ORDER, TIME_GRID, VARIANTS, query_fields
from mp_rbfn.kernel.errors import InvalidQueryError

SOLVE_HELP = """\
Solve the paper's jerk-minimal OCP (SPEC) for one query or a file of queries.

One query:   mp-rbfn solve V0 DELTA0 XF YF THETAF
             prints the 31 samples [t, x, y, v, delta, theta] and the solver's report.
A file:      mp-rbfn solve --queries Q.npy|Q.csv --out RESULT.npz [--workers K]
             Q has shape [N, 5] in the order v0 [m/s], delta0 [rad], xf [m], yf [m], thetaf [rad]
             (CSV: one query a line, optional header). RESULT.npz holds queries [N,5],
             feasible [N] bool, trajectories [N,31,5] ([x, y, v, delta, theta], NaN where
             infeasible), status, iterations, solve_time_s, constraint_violation, attempt
             (which solver run found the solution, "" where infeasible) and attempts.
A solve is feasible when the solver reports success and the returned point violates no
constraint by more than 1e-6. Where the solver stops short of convergence next to a
feasible point (fatrop's stall at a violation ~1e-8), the other solver takes over:
first warm-started from that point, then from the initial guess (--no-fallback: not).
The report says which attempt succeeded; times and iterations sum over the attempts.
"""

GENERATE_HELP = """\
Generate a dataset of OCP motion primitives over the paper's sampling grid (SPEC).

The grid is split into one task per (v0, delta0); each task grows its feasible set outward
from solved points, warm-starting every solve from a solved neighbour, after necessary
conditions have removed points no trajectory can reach. Each finished task is written
atomically as OUT/shards/shard-*.npz; run the same command again to resume an interrupted
run (finished shards are kept, nothing is recomputed). OUT/manifest.json records the
settings, counts, timing and a content hash.

Examples:
  mp-rbfn generate --out data/full --workers 2                  # the whole grid (~20 min on 2 cores)
  mp-rbfn generate --preset continuous --out data/continuous    # off the grid (hours)
  mp-rbfn generate --out data/quick --v0 5 8 --fraction 0.2     # a small slice
  mp-rbfn generate --out data/dask --scheduler tcp://host:8786  # on a Dask cluster
"""


def register(sub: Any) -> None:
    from mp_rbfn.training import cli_model

    _register_data_commands(sub)
    cli_model.register(sub)


def _register_data_commands(sub: Any) -> None:
    solve = sub.add_parser(
        "solve",
        help="solve the OCP for one query or a file of queries",
        description=SOLVE_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    solve.add_argument("query", nargs="*", type=float, metavar="Q",
                       help="V0 DELTA0 XF YF THETAF (m/s, rad, m, m, rad); with --variant a0: V0 DELTA0 A0 XF YF "
                       "THETAF (A0 in m/s^2)")  # fmt: skip
    solve.add_argument("--queries", type=Path, help="a .npy or .csv file of shape [N, 5] (--variant a0: [N, 6])")
    solve.add_argument("--out", type=Path, help="the .npz file to write (with --queries)")
    _add_solver_args(solve, default_max_iter=100)
    solve.add_argument("--variant", choices=VARIANTS, default="free-a0",
                       help="the OCP: free-a0 (the paper's, a(0) free; default) or a0 (a(0) = A0 fixed)")  # fmt: skip
    solve.add_argument(
        "--no-fallback", action="store_true", help="one solver run per query: no retry with the other solver"
    )
    solve.add_argument("--json", action="store_true", help="print the single solution as JSON")
    solve.set_defaults(handler=run_solve)

    gen = sub.add_parser(
        "generate",
        help="generate a dataset over the sampling grid (resumable)",
        description=GENERATE_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    gen.add_argument("--out", type=Path, required=True, help="output directory (created; re-run to resume)")
    from mp_rbfn.training.dataset.generate import GeneratorSettings  # numpy only

    settings_group = gen.add_argument_group("dataset settings (GeneratorSettings: they make the dataset's identity)")
    add_vehicle_arg(settings_group)
    add_flags(settings_group, GeneratorSettings)
    run = gen.add_argument_group("run")
    run.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes (default: all cores)")
    run.add_argument(
        "--max-count", type=int, default=None, help="stop starting tasks once this many feasible MPs are stored"
    )
    run.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="a Dask scheduler (tcp://host:8786) to run the tasks on instead of local workers",
    )
    run.add_argument(
        "--jit",
        action="store_true",
        help="each worker compiles the OCP with the system C compiler (gcc) before its first task: the same "
        "dataset (same content hash) at ~0.7x the time per solve, for ~15-30 s of compilation per worker",
    )
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    gen.set_defaults(handler=run_generate)

    veh = sub.add_parser(
        "vehicles", help="list the built-in vehicle profiles and their numbers", description=VEHICLES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    veh.add_argument("profile", nargs="*", metavar="NAME|FILE", help="show these (built-in names or TOML files) only")
    veh.add_argument("--json", action="store_true", help="print the profiles as JSON (name and every number)")
    veh.set_defaults(handler=run_vehicles)


VEHICLE_HELP = (
    "the vehicle profile: a built-in name (paper, ford-escort, bmw-320i, vw-vanagon; `mp-rbfn vehicles` lists "
    'their numbers) or a TOML file with base = "<name>" and the fields it overrides (default: paper)'
)


def add_vehicle_arg(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--vehicle NAME|FILE`` (SPEC "Vehicle profiles"), resolved by ``resolve_vehicle``."""
    parser.add_argument("--vehicle", default="paper", metavar="NAME|FILE", help=VEHICLE_HELP)


def resolve_vehicle(spec: str) -> Any:
    """The VehicleProfile of ``--vehicle`` (a bad one raises VehicleProfileError: exit code 2, the field named)."""
    from mp_rbfn.kernel.vehicle import resolve

    return resolve(spec)


VEHICLES_HELP = """\
The vehicle profiles (docs/spec.md, "Vehicle profiles"): every vehicle number the OCP, the domain, the
trust fields and the planner use. paper is the paper's BMW 320i (the default everywhere); ford-escort,
bmw-320i and vw-vanagon are CommonRoad's vehicles 1, 2, 3, read from commonroad-vehicle-models. Your
own vehicle is a TOML file with a base and the fields it overrides, e.g. my-car.toml:

  base = "ford-escort"      # a built-in profile (default: paper)
  name = "my-car"           # default: the file's stem
  wheelbase_m = 2.45
  delta_max_rad = 0.6

Then: mp-rbfn generate --preset continuous --vehicle my-car.toml --out data/my-car ...
"""


def run_vehicles(args: argparse.Namespace) -> int:
    from mp_rbfn.kernel.vehicle import BUILT_IN, NUMBER_FIELDS

    profiles = [resolve_vehicle(spec) for spec in (args.profile or BUILT_IN)]
    if args.json:
        print(json.dumps([p.as_dict() for p in profiles], indent=2))
        return 0
    width = max(len(p.name) for p in profiles) + 2
    print(f"{'field':<20}" + "".join(f"{p.name:>{width}}" for p in profiles))
    for key in NUMBER_FIELDS:
        print(f"{key:<20}" + "".join(f"{getattr(p, key):>{width}.6g}" for p in profiles))
    return 0


def _add_solver_args(parser: argparse.ArgumentParser, default_max_iter: int) -> None:
    parser.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="worker processes (default: all cores)"
    )
    add_vehicle_arg(parser)
    parser.add_argument(
        "--solver",
        choices=("fatrop", "ipopt"),
        default="fatrop",
        help="NLP solver (default: fatrop, the faster one; docs/benchmarks.md)",
    )
    parser.add_argument(
        "--max-iter",
        type=int,
        default=default_max_iter,
        help=f"solver iteration cap; hitting it counts as infeasible (default: {default_max_iter})",
    )
    parser.add_argument(
        "--jit",
        action="store_true",
        help="compile the OCP with the system C compiler (gcc) before solving: ~0.75x the time per solve for "
        "~10-20 s of compilation per worker, so for files of thousands of queries, not for one",
    )


# ----------------------------------------------------------------------------------------------
def run_solve(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise InvalidQueryError(f"--workers must be >= 1, got {args.workers}")
    if args.queries is not None:
        if args.query:
            raise InvalidQueryError("give either a query on the command line or --queries FILE, not both")
        if args.out is None:
            raise InvalidQueryError("--queries needs --out FILE.npz")
        return _solve_file(args)
    fields = query_fields(args.variant)
    if len(args.query) != len(fields):
        raise InvalidQueryError(
            f"a query is {len(fields)} numbers ({' '.join(f.upper() for f in fields)}), got {len(args.query)}"
        )
    return _solve_one(args)


def _solve_one(args: argparse.Namespace) -> int:
    from mp_rbfn.kernel.contract import r_max, validate_queries
    from mp_rbfn.training.ocp import UNREACHABLE_STATUS, solve_cold

    vehicle = resolve_vehicle(args.vehicle)
    fields = query_fields(args.variant)
    query = validate_queries(args.query, vehicle, fields)[0]
    sol = solve_cold(query, args.solver, args.max_iter, fallback=not args.no_fallback, jit=args.jit, vehicle=vehicle,
                     variant=args.variant)  # fmt: skip
    report: dict[str, Any] = {
        "query": dict(zip(fields, query.tolist(), strict=True)),
        "feasible": sol.feasible, "status": sol.status, "iterations": sol.iterations,
        "solve_time_s": round(sol.solve_time_s, 6), "constraint_violation": sol.constraint_violation,
        "cost": sol.cost, "attempt": sol.attempt if sol.feasible else None,
    }  # fmt: skip
    if args.json:
        report["attempts"] = [a.as_dict() for a in sol.attempts]
        report["time"] = TIME_GRID.tolist()
        report["states"] = list(STATE_ORDER)
        report["trajectory"] = sol.trajectory().tolist() if sol.feasible else None
        # the table's other columns: the OCP's acceleration state and its controls at each sample
        report["a"] = sol.states[:, OCP_STATE_ORDER.index("a")].tolist() if sol.feasible else None
        for k, name in enumerate(OCP_CONTROL_ORDER):
            report[name] = sol.controls[:, k].tolist() if sol.feasible else None
        print(json.dumps(_finite(report), indent=2))  # NaN / inf as null: JSON has neither
        return 0 if sol.feasible else 1
    if sol.status == UNREACHABLE_STATUS:  # no iterate to show: no solve ran
        reach, limit = float(np.hypot(query[-3], query[-2])), float(r_max(query[0], vehicle))
        print(f"INFEASIBLE: the end pose is {reach:g} m away, beyond r_max(v0) = {limit:.1f} m, the "
              "farthest the vehicle drives in 3 s; no solve was run", file=sys.stderr)  # fmt: skip
        return 1
    print(f"{'t':>5} " + " ".join(f"{s:>9}" for s in STATE_ORDER) + f" {'a':>9} {'j_long':>9} {'v_delta':>9}")
    traj = sol.trajectory()
    for k, t in enumerate(TIME_GRID):
        extra = (sol.states[k, 5], *sol.controls[k])
        print(f"{t:5.1f} " + " ".join(f"{v:9.4f}" for v in (*traj[k], *extra)))
    print(" ".join(f"{k}={v}" for k, v in report.items() if k != "query"))
    if len(sol.attempts) > 1:
        print("attempts: " + "; ".join(f"{a.name} {a.status} ({a.iterations} it, {a.solve_time_s * 1e3:.1f} ms, "
                                       f"violation {a.constraint_violation:.1e})" for a in sol.attempts))  # fmt: skip
    if not sol.feasible:
        print("INFEASIBLE: the trajectory above is the solver's last iterate, not a valid primitive", file=sys.stderr)
    return 0 if sol.feasible else 1


def _solve_file(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mp_rbfn.kernel.queries_io import load_queries
    from mp_rbfn.training.dataset.batch import solve_batch

    vehicle = resolve_vehicle(args.vehicle)
    queries = load_queries(args.queries, vehicle, query_fields(args.variant))
    if args.out.suffix != ".npz":
        raise InvalidQueryError(f"--out must end in .npz, got {args.out}")
    workers = min(args.workers, len(queries))
    log, started, solved = LogProgress(len(queries)), time.monotonic(), [0]

    def progress(n: int) -> None:
        bar.update(n)
        solved[0] += n
        now = time.monotonic()
        if bar.disable and log.due(solved[0], now):  # not a terminal (a log file): a line now and then
            print(f"solve: {solved[0]}/{len(queries)} queries, {solved[0] / max(now - started, 1e-9):.1f} OCP/s",
                  flush=True)  # fmt: skip

    with tqdm(total=len(queries), unit="OCP", desc="solve", disable=None) as bar:
        result = solve_batch(
            queries, workers=workers, solver=args.solver, max_iter=args.max_iter, progress=progress,
            fallback=not args.no_fallback, jit=args.jit, vehicle=vehicle, variant=args.variant,
        )  # fmt: skip
    import io

    from mp_rbfn.kernel.atomic import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, **result.as_npz_dict())  # type: ignore[arg-type]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out, buf.getvalue())
    n_feas = int(result.feasible.sum())
    n_fallback = int(np.sum(result.feasible & (result.attempts > 1)))
    print(
        f"{len(queries)} queries, {n_feas} feasible ({n_fallback} by a fallback attempt), "
        f"{len(queries) - n_feas} infeasible; median solve {np.median(result.solve_time_s) * 1e3:.2f} ms; "
        f"wrote {args.out}"
    )
    return 0


def _finite(obj: Any) -> Any:
    """NaN / inf as None, in nested dicts and lists (json.dumps writes them as NaN / Infinity, which are no JSON)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


class LogProgress:
    """When a command without a terminal (a log file, compose, CI) prints a progress line: at the start, after each
    ~5 % of the work, at least once a minute while work finishes, and at the end."""

    def __init__(self, total: int, min_interval_s: float = 60.0) -> None:
        self.total, self.step, self.min_interval_s = total, max(1, total // 20), min_interval_s
        self._last: tuple[int, float] | None = None  # (work done, time) of the last line

    def due(self, done: int, now: float) -> bool:
        last = self._last
        same_bucket = last is not None and done != self.total and done // self.step == last[0] // self.step
        if last is not None and same_bucket and (done == last[0] or now - last[1] < self.min_interval_s):
            return False
        self._last = (done, now)
        return True


# ----------------------------------------------------------------------------------------------
def run_generate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mp_rbfn.training.dataset.format import TaskCounts
    from mp_rbfn.training.dataset.generate import GeneratorSettings, generate, preset_grid

    vehicle = resolve_vehicle(args.vehicle)
    settings = from_args(GeneratorSettings, args, grid=preset_grid(args.preset, vehicle), vehicle=vehicle)
    settings.validate()
    if args.max_count is not None and args.max_count < 1:
        raise InvalidQueryError(f"--max-count must be >= 1, got {args.max_count}")
    n_tasks = len(settings.tasks())
    bar = tqdm(total=n_tasks, unit="task", desc="generate", disable=True if args.no_progress else None)
    log = LogProgress(n_tasks)
    # The rate counts this run only: the MPs stored since the first call (the tasks done before) over the time since
    # then, on our own clock (tqdm's "elapsed" is 0 while the bar is disabled: every log said ~1.7e12 MP/s).
    first: list[tuple[int, float]] = []

    def progress(finished: int, counts: TaskCounts) -> None:
        now = time.monotonic()
        if not first:
            first.append((counts.feasible, now))
        rate = (counts.feasible - first[0][0]) / max(now - first[0][1], 1e-9)
        bar.n = finished
        bar.set_postfix(feasible=counts.feasible, infeasible=counts.infeasible, mp_per_s=f"{rate:.0f}")
        bar.refresh()
        if bar.disable and not args.no_progress and log.due(finished, now):  # not a terminal (a log file)
            shown = f"{rate:.0f} MP/s" if now > first[0][1] else "starting"
            print(f"generate: {finished}/{n_tasks} tasks, {counts.feasible} feasible, {counts.infeasible} "
                  f"infeasible, {shown}", flush=True)  # fmt: skip

    summary = generate(args.out, settings, workers=args.workers, scheduler=args.scheduler, max_count=args.max_count,
                       progress=progress, jit=args.jit)  # fmt: skip
    bar.close()
    c = summary.counts
    print(f"tasks: {summary.tasks_total} ({summary.tasks_done_before} already done, {summary.tasks_run} run now)")
    print(
        f"grid points in domain: {c.candidates}  skipped: {c.skipped}  attempted: {c.attempted}  "
        f"infeasible: {c.infeasible}  feasible: {c.feasible}"
    )
    print(
        f"this run: {summary.wall_time_s:.1f} s wall; content hash {summary.content_hash[:16]}; "
        f"manifest {args.out / 'manifest.json'}"
    )
    return 0
