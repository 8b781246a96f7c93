"""Dataset generation throughput on a fixed slice of a preset, and the projected time for the whole target.

``mp_rbfn.training.dataset.generate.generate`` into a temporary directory with N worker processes: feasible MPs per
second, infeasible solves per feasible MP, the workers' CPU time, and the target's time at this rate (measured) and
at full occupancy (the CPU-time rate times the workers, i.e. no waiting for a busy core).

- ``--preset paper`` (the default): the slice v0 10..12 m/s, delta0 -0.1..0.1 rad; the target is the whole grid
  (2.6 M feasible MPs in < 3 h);
- ``--preset continuous``: 2 % of the continuous preset's tasks from 6 to 28 m/s (a seeded even sample: the
  preset's task order is shuffled), the speeds that hold most of its MPs; the target is issue 11's 1 M feasible
  MPs in <= 3 h;
- ``--quick``: one task at v0 4 m/s;
- ``--jit``: the slice twice, plain and with ``generate(jit=True)`` (each worker compiles its OCP with gcc first),
  one after the other: both rates, the ratio, and whether the two datasets are the same (content hash).

    .venv/bin/python benchmarks/bench_generate.py [--quick] [--preset continuous] [--workers 2] [--jit] [--write-docs]
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import common

from mp_rbfn.training.dataset.generate import GeneratorSettings, RunSummary, generate

GRID_FEASIBLE_MPS = 2.6e6  # SPEC "The sampling domain": about 2.6 million feasible grid points
TARGET_MPS_PER_S = 250.0
TARGET_GRID_HOURS = 3.0
FULL_SLICE = GeneratorSettings(v0_range=(10.0, 12.0), delta0_range=(-0.1, 0.1))  # 1-3 min on 2 workers
CONTINUOUS_SLICE = GeneratorSettings.for_preset("continuous", v0_range=(6.0, 28.0), fraction=0.02)
CONTINUOUS_TARGET_MPS = 1e6  # issue 11: at least 1 M feasible MPs of the continuous preset in <= 3 h on 2 cores
QUICK_SLICE = GeneratorSettings(v0_range=(4.0, 4.0), delta0_range=(0.0, 0.0), thetaf_range=(-0.16, 0.16))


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

    target_mps: float = GRID_FEASIBLE_MPS  # the MPs whose generation time is projected
    content_hash: str = ""  # the dataset's (equal for equal datasets)

    @property
    def dedicated_grid_hours(self) -> float:
        return self.target_mps / self.dedicated_feasible_per_s / 3600.0

    @property
    def infeasible_per_feasible(self) -> float:
        return self.infeasible / self.feasible if self.feasible else float("nan")

    @property
    def grid_hours(self) -> float:
        return self.target_mps / self.feasible_per_s / 3600.0


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def measure_throughput(
    settings: GeneratorSettings, workers: int, target_mps: float = GRID_FEASIBLE_MPS, jit: bool = False
) -> Throughput:
    """One generation run; the worker processes' CPU time is read from RUSAGE_CHILDREN after the pool exits."""
    load_before = os.getloadavg()
    cpu0 = _children_cpu_s()
    with tempfile.TemporaryDirectory(prefix="bench-ocp-") as tmp:
        summary: RunSummary = generate(Path(tmp) / "dataset", settings, workers=workers, jit=jit)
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
        target_mps=target_mps,
        content_hash=summary.content_hash,
    )


def span(lo_hi: tuple[float, float]) -> str:
    lo, hi = lo_hi
    return f"{lo:g}" if lo == hi else f"{lo:g}..{hi:g}"


def describe_slice(s: GeneratorSettings, tasks: int, workers: int) -> str:
    """The report's sentence on what was generated."""
    return (
        f"Preset {s.preset}, slice v0 {span(s.v0_range)} m/s, delta0 {span(s.delta0_range)} rad, thetaf "
        f"{span(s.thetaf_range)} rad, fraction {s.fraction:g} ({tasks} tasks, solver {s.solver}, max_iter "
        f"{s.max_iter}), {workers} worker processes"
    )


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_generate.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--workers", type=int, default=2, help="worker processes")
    p.add_argument("--preset", choices=("paper", "continuous"), default="paper",
                   help="paper: a grid slice, projected to the whole grid; continuous: 2 %% of the continuous "
                   "preset's tasks at 6-28 m/s, projected to 1 M MPs")  # fmt: skip
    p.add_argument("--jit", action="store_true", help="also run the slice with jit=True (one run after the other)")
    args = p.parse_args(argv)
    continuous = args.preset == "continuous" and not args.quick
    settings = QUICK_SLICE if args.quick else CONTINUOUS_SLICE if continuous else FULL_SLICE
    target = CONTINUOUS_TARGET_MPS if continuous else GRID_FEASIBLE_MPS
    what = "1 M continuous MPs" if continuous else f"whole grid ({GRID_FEASIBLE_MPS / 1e6:.1f} M feasible MPs)"
    common.log(f"generating {len(settings.tasks())} tasks with {args.workers} workers ...")
    tp = measure_throughput(settings, args.workers, target)
    if args.jit:
        return jit_report(args, argv, settings, tp, target, what)
    lines = common.header(argv, args.quick, ["casadi"])
    lines += [describe_slice(settings, tp.tasks, tp.workers) + ".", ""]
    lines += common.table(
        ["figure", "value"],
        [
            ["feasible MPs", tp.feasible],
            ["infeasible solves", f"{tp.infeasible} ({common.fmt(tp.infeasible_per_feasible)} per feasible MP)"],
            ["wall time", f"{tp.wall_s:.1f} s"],
            [
                f"feasible MPs per second ({tp.workers} workers)",
                f"{common.fmt(tp.feasible_per_s, 1)} ({common.fmt(tp.feasible_per_s / tp.workers, 1)} per worker)",
            ],
            [
                "mean solver time per attempted solve (warm-started)",
                f"{common.fmt(1e3 * tp.solve_s / max(tp.attempted, 1))} ms",
            ],
            [f"projected {what}", f"{common.fmt(tp.grid_hours, 1)} h"],
            [
                "worker CPU time (user + sys)",
                f"{tp.worker_cpu_s:.1f} s ({tp.cpu_utilisation:.0%} of {tp.workers} x wall)",
            ],
            ["load average (1 min) before / after", f"{tp.load_before[0]:.2f} / {tp.load_after[0]:.2f}"],
            ["feasible MPs per worker CPU second", common.fmt(tp.feasible_per_cpu_s, 1)],
            [
                f"full-occupancy estimate on {tp.workers} cores (CPU-time rate x {tp.workers})",
                f"{common.fmt(tp.dedicated_feasible_per_s, 1)} /s, {what} {common.fmt(tp.dedicated_grid_hours, 1)} h",
            ],
        ],
    )
    if continuous:
        lines += ["", f"Target: 1 M continuous MPs in <= {TARGET_GRID_HOURS:g} h on 2 cores: {tp.grid_hours:.1f} h "
                  f"(estimate {tp.dedicated_grid_hours:.1f} h)."]  # fmt: skip
        return common.finish(args, "bench_generate_continuous", lines)
    lines += [
        "",
        f"Target: >= {TARGET_MPS_PER_S:g} feasible MPs/s on 2 cores: {tp.feasible_per_s:.1f} /s (full-occupancy "
        f"estimate {tp.dedicated_feasible_per_s:.1f} /s); whole grid < {TARGET_GRID_HOURS:g} h: {tp.grid_hours:.1f} h "
        f"(estimate {tp.dedicated_grid_hours:.1f} h).",
    ]
    return common.finish(args, "bench_generate", lines)


def jit_report(args: Any, argv: list[str], settings: GeneratorSettings, plain: Throughput, target: float,
               what: str) -> int:  # fmt: skip
    """The slice again with jit=True, after a timed build of one compiled OCP here (each worker pays as much once,
    in parallel, inside the jit run's wall time)."""
    import time

    from mp_rbfn.training.ocp import JerkOptimalOcp

    common.log("compiling one OCP here (its build time) ...")
    start = time.perf_counter()
    JerkOptimalOcp(settings.solver, max_iter=settings.max_iter, jit=True)
    compile_s = time.perf_counter() - start
    common.log(f"generating {len(settings.tasks())} tasks with {args.workers} compiled workers ...")
    jit = measure_throughput(settings, args.workers, target, jit=True)
    steady = jit.feasible / max(jit.wall_s - compile_s, 1e-9)  # the rate once the workers have compiled
    lines = common.header(argv, args.quick, ["casadi"])
    lines += [
        describe_slice(settings, plain.tasks, args.workers)
        + f"; plain first, then jit (gcc -O2; one compilation timed here: {compile_s:.1f} s).",
        "",
    ]
    rows: list[list[object]] = [
        ["feasible MPs", plain.feasible, jit.feasible, ""],
        ["wall time [s]", f"{plain.wall_s:.1f}", f"{jit.wall_s:.1f} (compilation included)",
         f"{jit.wall_s / plain.wall_s:.2f}x"],
        ["mean solver time per attempted solve [ms]", common.fmt(1e3 * plain.solve_s / max(plain.attempted, 1)),
         common.fmt(1e3 * jit.solve_s / max(jit.attempted, 1)),
         f"{(jit.solve_s / max(jit.attempted, 1)) / (plain.solve_s / max(plain.attempted, 1)):.2f}x"],
        ["feasible MPs per second", common.fmt(plain.feasible_per_s, 1),
         f"{common.fmt(jit.feasible_per_s, 1)} ({common.fmt(steady, 1)} once compiled)",
         f"{jit.feasible_per_s / plain.feasible_per_s:.2f}x ({steady / plain.feasible_per_s:.2f}x)"],
        [f"projected {what} [h]", common.fmt(plain.grid_hours, 2), common.fmt(target / steady / 3600.0, 2), ""],
        ["worker CPU time [s]", f"{plain.worker_cpu_s:.1f}", f"{jit.worker_cpu_s:.1f}", ""],
        ["load average (1 min) before / after", f"{plain.load_before[0]:.2f} / {plain.load_after[0]:.2f}",
         f"{jit.load_before[0]:.2f} / {jit.load_after[0]:.2f}", ""],
    ]  # fmt: skip
    lines += common.table(["figure", "plain", "jit", "jit / plain"], rows)
    same = plain.content_hash == jit.content_hash
    lines += ["", f"The same dataset (content hash): {'yes' if same else '**no**'} ({plain.content_hash[:16]})."]
    block = "bench_generate_continuous_jit" if settings.preset == "continuous" else "bench_generate_jit"
    common.finish(args, block, lines)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
