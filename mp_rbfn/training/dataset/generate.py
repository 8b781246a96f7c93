"""Dataset generation over the SPEC sampling grid: tasks, workers, atomic shards, resume, manifest.

One task is one (v0, delta0) pair: a flood fill over its (xf, yf, thetaf) lattice
(``mp_rbfn.training.dataset.floodfill``). Each finished task becomes one shard ``shards/shard-VVV-DDD.npz``, written
by the coordinating process with write + fsync + rename, so a shard on disk is always complete. A
run started again on the same directory skips every task whose shard exists: nothing finished is
recomputed and, because a task's result depends only on its settings, the resumed dataset equals an
uninterrupted one (the manifest's content hash says so).

Workers are local processes (``concurrent.futures.ProcessPoolExecutor``) or a Dask cluster
(``distributed.Client(...).get_executor()``): both are ``concurrent.futures.Executor``s, so the same
code drives them. Local workers die with the coordinator, however it ends (SIGKILL and SIGTERM included):
each asks the kernel for SIGKILL when its parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``) and also watches
its parent from a thread (other systems), so a killed run leaves no solver running beside the resumed one.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from mp_rbfn.flags import flag
from mp_rbfn.kernel.atomic import atomic_write_json, npz_bytes
from mp_rbfn.kernel.contract import (
    N_NODES,
    OCP_MAX_ITER,
    THETAF_RANGE_RAD,
    VARIANTS,
    SamplingGrid,
    initial_acceleration_range,
    initial_state_admissible,
    query_fields,
)
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile, from_dict
from mp_rbfn.training.dataset.domain import A0_RANGE_SHARE, steering_edge, task_grid
from mp_rbfn.training.dataset.format import (
    FORMAT_VERSION,
    SETTINGS_FILE,
    SHARD_DIR,
    GenerationError,
    TaskCounts,
    finished_shards,
    read_counts,
    shard_paths,
    write_manifest,
    write_shard,
)

log = logging.getLogger(__name__)

PRESETS = ("paper", "continuous")
# The continuous preset: v0 every 0.5 m/s (each task jittered by up to +-0.25 m/s), this many initial
# steering values per speed spread over the lateral-acceleration limit, end poses jittered in their cells.
CONTINUOUS_V0_STEP_M_S = 0.5
LOW_SPEEDS_FIRST_M_S = 6.0  # continuous tasks below this v0 are scheduled first


@dataclass(frozen=True)
class GeneratorSettings:
    """Everything that determines the dataset's content (and so its hash)."""

    grid: SamplingGrid = field(default_factory=SamplingGrid)  # set by the preset (for_preset)
    v0_range: tuple[float, float] = field(default=(0.0, 28.0), metadata=flag("--v0", "initial-speed range [m/s]"))
    delta0_range: tuple[float, float] = field(
        default=(-1.0, 1.0), metadata=flag("--delta0", "initial-steering range [rad]")
    )
    thetaf_range: tuple[float, float] = field(
        default=THETAF_RANGE_RAD, metadata=flag("--thetaf", "final-yaw range [rad]")
    )
    fraction: float = field(
        default=1.0,
        metadata=flag("--fraction", "share of the admissible (v0, delta0) tasks of every v0, evenly spaced in "
                      "delta0 (paper; continuous: a prefix of the shuffled tasks), in (0, 1]"),
    )  # fmt: skip
    seed: int = field(default=0, metadata=flag("--seed", "seed of --fraction's picks and of the continuous jitter"))
    solver: Literal["fatrop", "ipopt"] = field(
        default="fatrop", metadata=flag("--solver", "NLP solver (fatrop, the faster one; docs/benchmarks.md)")
    )
    max_iter: int = field(
        default=OCP_MAX_ITER, metadata=flag("--max-iter", "solver iteration cap; hitting it counts as infeasible")
    )
    preset: Literal["paper", "continuous"] = field(
        default="paper",
        metadata=flag("--preset", "paper: the SPEC grid (v0 step 1 m/s, delta0 step 0.1 rad, end poses on the "
                      "3 m x 1 m x 0.16 rad lattice); continuous: v0 every ~0.5 m/s, --steering-count delta0 per "
                      "speed spread over the lateral-acceleration limit, every value jittered off the lattice"),
    )  # fmt: skip
    steering_count: int = field(
        default=15, metadata=flag("--steering-count", "continuous preset: initial steering values per speed")
    )
    variant: Literal["free-a0", "a0"] = field(
        default="free-a0",
        metadata=flag("--variant", "the OCP: free-a0 (the paper's, a(0) free) or a0 (a(0) = a0 fixed, queries "
                      "(v0, delta0, a0, xf, yf, thetaf); continuous preset only)"),
    )  # fmt: skip
    accel_count: int = field(
        default=6, metadata=flag("--accel-count", "a0 variant: initial accelerations per (v0, delta0)")
    )
    # The vehicle profile (SPEC "Vehicle profiles"); the CLI's --vehicle NAME|FILE sets it.
    vehicle: VehicleProfile = PAPER

    @staticmethod
    def for_preset(preset: str, vehicle: VehicleProfile = PAPER, **overrides: object) -> GeneratorSettings:
        """The settings of a named preset for ``vehicle``; ``overrides`` replace single fields."""
        grid = preset_grid(preset, vehicle)
        return GeneratorSettings(grid=grid, preset=preset, vehicle=vehicle, **overrides)  # type: ignore[arg-type]

    def validate(self) -> None:
        if self.preset not in PRESETS:
            raise GenerationError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        if self.preset == "paper" and not self.vehicle.same_vehicle(PAPER):
            raise GenerationError(
                f"the paper grid preset belongs to the paper vehicle; for {self.vehicle.name!r} use --preset "
                "continuous (its initial steering spread over that vehicle's own limit)"
            )
        if self.variant not in VARIANTS:
            raise GenerationError(f"variant must be one of {', '.join(VARIANTS)}, got {self.variant!r}")
        if self.variant == "a0" and self.preset != "continuous":
            raise GenerationError("the a0 variant has the continuous preset only (--preset continuous)")
        if self.accel_count < 1:
            raise GenerationError(f"accel_count must be >= 1, got {self.accel_count}")
        if self.steering_count < 2:
            raise GenerationError(f"steering_count must be >= 2, got {self.steering_count}")
        for name in ("v0_range", "delta0_range", "thetaf_range"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi)) or lo > hi:
                raise GenerationError(f"{name}: need finite LO <= HI, got {lo} {hi}")
        if self.v0_range[0] < 0:
            raise GenerationError(f"v0_range: velocities are >= 0 m/s, got {self.v0_range[0]}")
        if not 0.0 < self.fraction <= 1.0:
            raise GenerationError(f"fraction must be in (0, 1], got {self.fraction}")
        if self.solver not in ("fatrop", "ipopt"):
            raise GenerationError(f"solver must be fatrop or ipopt, got {self.solver!r}")
        if self.max_iter < 1:
            raise GenerationError(f"max_iter must be >= 1, got {self.max_iter}")

    def to_json(self) -> dict[str, object]:
        data = asdict(self)
        # Datasets of the paper's vehicle and OCP predate profiles and variants: their identity (and hash) stays
        # what it was. The a0 fields belong to the a0 variant's identity only.
        if self.vehicle == PAPER:
            del data["vehicle"]
        if self.variant == "free-a0":
            del data["variant"], data["accel_count"]
        return data

    @staticmethod
    def from_json(data: dict[str, object]) -> GeneratorSettings:
        raw = dict(data)
        raw["grid"] = SamplingGrid(**raw["grid"])  # type: ignore[arg-type]
        raw["vehicle"] = from_dict(raw["vehicle"], "dataset settings") if "vehicle" in raw else PAPER  # type: ignore[arg-type]
        for key in ("v0_range", "delta0_range", "thetaf_range"):
            raw[key] = tuple(raw[key])  # type: ignore[arg-type]
        return GeneratorSettings(**raw)  # type: ignore[arg-type]

    def tasks(self) -> list[Task]:
        """The (v0, delta0) tasks in scheduling order: largest first, for load balance."""
        if self.preset == "continuous":
            return self._continuous_tasks()
        v0s = [v for v in self.grid.v0_values() if self.v0_range[0] - 1e-9 <= v <= self.v0_range[1] + 1e-9]
        d0s = [d for d in self.grid.delta0_values() if self.delta0_range[0] - 1e-9 <= d <= self.delta0_range[1] + 1e-9]
        tasks = [Task(float(v), float(d), self) for v in v0s for d in d0s]
        if not tasks:
            raise GenerationError(
                f"no grid values of v0 in {self.v0_range} and delta0 in {self.delta0_range} "
                f"(grid steps {self.grid.v0_step} m/s and {self.grid.delta0_step} rad)"
            )
        if self.fraction < 1.0:
            tasks = self._stratified_share(tasks)
        return sorted(tasks, key=lambda t: (-t.v0, abs(t.delta0), t.delta0))

    def _continuous_tasks(self) -> list[Task]:
        """Tasks off the paper grid: v0 near every 0.5 m/s, ``steering_count`` delta0 per speed.

        Each task's v0 is jittered by up to half a step and its lateral acceleration a_lat0 by up to half
        the spacing of its steering index, so the dataset covers v0 and delta0 continuously. The order is a
        seeded shuffle: any prefix (an interrupted run, --max-count) is an even sample of the whole domain.
        """
        rng = np.random.default_rng([self.seed, 11])
        accel_rng = np.random.default_rng([self.seed, 13])  # its own stream: the free-a0 tasks stay what they were
        n = self.steering_count
        base = np.linspace(-1.0, 1.0, n)
        tasks: list[Task] = []
        for iv, v_grid in enumerate(self.grid.v0_values()):
            jit_v, jit_d = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5, n)
            v0 = float(np.clip(v_grid + jit_v * self.grid.v0_step, self.grid.v0_min, self.grid.v0_max))
            if not self.v0_range[0] - 1e-9 <= v0 <= self.v0_range[1] + 1e-9:
                continue
            unit = np.clip(base + jit_d * (2.0 / (n - 1)), -1.0, 1.0)  # position in the a_lat0 range
            edge = steering_edge(v0, self.vehicle)
            for j in range(n):
                d0 = float(np.arctan(unit[j] * np.tan(edge)))
                if self.delta0_range[0] - 1e-9 <= d0 <= self.delta0_range[1] + 1e-9:
                    tasks += self._accelerations(Task(v0, d0, self, index=(iv, j)), accel_rng)
        if not tasks:
            raise GenerationError(f"no continuous tasks with v0 in {self.v0_range} and delta0 in {self.delta0_range}")
        order = rng.permutation(len(tasks))
        tasks = [tasks[i] for i in order]
        if self.fraction < 1.0:
            tasks = tasks[: max(1, round(self.fraction * len(tasks)))]
        # Low speeds first (order only, the content is the same): their tasks are small (few feasible end
        # poses, most with a large delta0), so a partial dataset still covers them fully.
        tasks.sort(key=lambda t: t.v0 >= LOW_SPEEDS_FIRST_M_S)
        return tasks

    def _accelerations(self, task: Task, rng: np.random.Generator) -> list[Task]:
        """The a0 variant: ``accel_count`` tasks of (v0, delta0), a0 stratified over what the g-g ellipse admits
        at t = 0 (``initial_acceleration_range``, to ``A0_RANGE_SHARE`` of each side), one jittered value per stratum.
        The free variant: the task itself."""
        if self.variant == "free-a0":
            return [task]
        lo, hi = (float(x) * A0_RANGE_SHARE for x in initial_acceleration_range(task.v0, task.delta0, self.vehicle))
        if not (np.isfinite(lo) and np.isfinite(hi)):
            return []  # even a0 = 0 breaks the ellipse at t = 0: no start state to learn from
        unit = (np.arange(self.accel_count) + rng.uniform(0.0, 1.0, self.accel_count)) / self.accel_count
        assert task.index is not None
        return [replace(task, a0=float(lo + (hi - lo) * u), index=(*task.index, m)) for m, u in enumerate(unit)]

    def _stratified_share(self, tasks: list[Task]) -> list[Task]:
        """``fraction`` of the admissible tasks of every v0, evenly spaced in delta0; each v0 keeps one at least.

        Stratifying by v0 keeps the whole speed range in a partial dataset (at high speed only delta0 = 0
        passes the g-g ellipse at t = 0, so a plain draw over all tasks would lose it), and systematic
        sampling with a ``seed``-drawn start spreads the kept delta0 over the admissible range.
        """
        rng = np.random.default_rng(self.seed)
        kept: list[Task] = []
        for v0 in sorted({t.v0 for t in tasks}):
            admissible = (t for t in tasks if t.v0 == v0 and initial_state_admissible(t.v0, t.delta0, self.vehicle))
            stratum = sorted(admissible, key=lambda t: t.delta0)
            if not stratum:
                continue
            keep = max(1, round(self.fraction * len(stratum)))
            stride = len(stratum) / keep
            picks = ((rng.uniform() + np.arange(keep)) * stride).astype(int)
            kept.extend(stratum[i] for i in picks)
        return kept


def preset_grid(preset: str, vehicle: VehicleProfile = PAPER) -> SamplingGrid:
    """The sampling grid of a preset: the paper's, or the continuous one (v0 every 0.5 m/s up to the vehicle's
    v_max; its delta0 values come from the vehicle's own steering limit, ``steering_edge``)."""
    if preset not in PRESETS:
        raise GenerationError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    if preset == "paper":
        return SamplingGrid()
    return SamplingGrid(v0_step=CONTINUOUS_V0_STEP_M_S, v0_max=vehicle.v_max_m_s)


@dataclass(frozen=True)
class Task:
    v0: float
    delta0: float
    settings: GeneratorSettings
    index: tuple[int, ...] | None = None  # continuous preset: (v0 index, steering index[, a0 index])
    a0: float | None = None  # the a0 variant's initial acceleration [m/s^2]

    @property
    def name(self) -> str:
        if self.index is not None and len(self.index) == 3:
            return f"shard-c{self.index[0]:03d}-s{self.index[1]:02d}-a{self.index[2]:02d}"
        if self.index is not None:
            return f"shard-c{self.index[0]:03d}-s{self.index[1]:02d}"
        # v0 in dm/s and delta0 in mrad: exact integers on the grid, so names never collide.
        return f"shard-v{round(self.v0 * 10):04d}-d{round(self.delta0 * 1000):+05d}"

    @property
    def jitter_seed(self) -> int | None:
        """Seed of the end-pose jitter (continuous preset only), fixed by the settings' seed and the index."""
        if self.index is None:
            return None
        seed = (self.settings.seed * 1_000_003 + self.index[0]) * 101 + self.index[1]
        return seed if len(self.index) == 2 else seed * 16 + self.index[2] + 1


# ----------------------------------------------------------------------------------------------
# Worker side
# ----------------------------------------------------------------------------------------------
def run_task(task: Task, jit: bool = False) -> tuple[str, bytes, dict[str, float]]:
    """Solve one task; returns (shard name, .npz bytes, counts). Runs in a worker. ``jit``: the worker's OCP is
    compiled with the system C compiler first (the same solutions, faster; not part of the dataset's identity)."""
    from mp_rbfn.training.dataset.floodfill import flood_fill
    from mp_rbfn.training.ocp import cached_ocp

    t0 = time.perf_counter()
    settings = task.settings
    grid = task_grid(task.v0, task.delta0, settings.grid, settings.vehicle, jitter_seed=task.jitter_seed, a0=task.a0)
    in_theta = (grid.thetaf >= settings.thetaf_range[0] - 1e-9) & (grid.thetaf <= settings.thetaf_range[1] + 1e-9)
    grid.candidate[:, :, ~in_theta] = False
    grid.admissible[:, :, ~in_theta] = False
    result, attempted = flood_fill(
        cached_ocp(settings.solver, settings.max_iter, jit, settings.vehicle, settings.variant), grid
    )
    n_feas = len(result.feasible_queries)
    width = len(query_fields(settings.variant))  # 5, or 6 in the a0 variant
    arrays: dict[str, np.ndarray] = {
        "queries": _stack(result.feasible_queries, (width,)).astype(np.float32),
        "trajectories": _stack(result.trajectories, (N_NODES, 5)).astype(np.float32),
        "accelerations": _stack(result.accelerations, (N_NODES,)).astype(np.float32),
        "costs": np.asarray(result.costs, dtype=np.float64),
        "infeasible_queries": _stack(result.infeasible_queries, (width,)).astype(np.float32),
    }
    counts = TaskCounts(
        candidates=int(grid.candidate.sum()),
        skipped=int(grid.candidate.sum() - (attempted & grid.candidate).sum()),
        attempted=int(attempted.sum()),
        infeasible=len(result.infeasible_queries),
        feasible=n_feas,
        solve_time_s=result.solve_time_s,
        wall_time_s=time.perf_counter() - t0,
    )
    return task.name, npz_bytes(arrays), asdict(counts)


def _stack(items: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    return np.stack(items) if items else np.zeros((0, *shape))


# ----------------------------------------------------------------------------------------------
# Coordinator side
# ----------------------------------------------------------------------------------------------
@contextmanager
def make_executor(workers: int, scheduler: str | None) -> Iterator[tuple[cf.Executor, int]]:
    """A local process pool, or a Dask cluster's executor; yields (executor, parallel slots)."""
    if scheduler is not None:
        from distributed import Client

        with Client(scheduler) as client:
            slots = max(1, sum(client.nthreads().values()))
            yield client.get_executor(pure=False), slots
        return
    # spawn, not fork: a forked worker would inherit the run's lock and keep it after a killed run.
    import multiprocessing

    with cf.ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn"), initializer=die_with_parent,
        initargs=(os.getpid(),),
    ) as pool:  # fmt: skip
        yield pool, workers


_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_PARENT_POLL_S = 1.0


def die_with_parent(parent: int) -> None:
    """Run in each local worker at start: end this process when ``parent`` (the coordinator) is gone.

    Linux: the kernel sends SIGKILL the moment the parent dies (``prctl(PR_SET_PDEATHSIG)``; a solve in C never
    sees Python code run). Everywhere, a daemon thread polls the parent too. A parent already gone: exit now.
    """
    if sys.platform.startswith("linux"):
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed (errno %d); the worker watches its parent", ctypes.get_errno())
    if os.getppid() != parent:  # the coordinator died before the line above took effect
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), name="watch-parent", daemon=True).start()


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(_PARENT_POLL_S)
        if os.getppid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)


@dataclass
class RunSummary:
    out_dir: Path
    counts: TaskCounts
    tasks_total: int
    tasks_done_before: int
    tasks_run: int
    wall_time_s: float
    content_hash: str

    @property
    def feasible_per_s(self) -> float:
        return self.counts.feasible / self.wall_time_s if self.wall_time_s > 0 else 0.0


def prepare_out_dir(out_dir: Path, settings: GeneratorSettings) -> set[str]:
    """Create or re-open the output directory; returns the shard names already finished.

    Refuses a directory generated with other settings, so two datasets are never mixed.
    """
    shard_dir = out_dir / SHARD_DIR
    shard_dir.mkdir(parents=True, exist_ok=True)
    settings_path = out_dir / SETTINGS_FILE
    wanted = _identity(settings)
    if settings_path.exists():
        try:
            have = json.loads(settings_path.read_text())
        except json.JSONDecodeError as exc:
            raise GenerationError(f"{settings_path} is corrupt ({exc}); delete the directory to start over") from None
        if have != json.loads(json.dumps(wanted)):
            raise GenerationError(
                f"{out_dir} holds a dataset generated with other settings ({settings_path}); "
                "use another --out directory or delete this one"
            )
    else:
        atomic_write_json(settings_path, wanted)
    for stale in shard_dir.glob(".*.tmp"):
        stale.unlink()  # a temp file is a write that never completed; its task reruns
    return finished_shards(out_dir)


def _identity(settings: GeneratorSettings) -> dict[str, object]:
    """What makes two runs' shards interchangeable: the settings, the shard format, the solver build."""
    import casadi

    return {
        "settings": settings.to_json(),
        "format_version": FORMAT_VERSION,
        "casadi": getattr(casadi, "__version__", "?"),
    }


@contextmanager
def _exclusive(out_dir: Path) -> Iterator[None]:
    """One run per output directory: a second would delete the first's temp files and redo its tasks."""
    import fcntl

    with open(out_dir / ".lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise GenerationError(f"another mp-rbfn generate is running on {out_dir}") from None
        yield


def generate(
    out_dir: Path,
    settings: GeneratorSettings,
    workers: int = 1,
    scheduler: str | None = None,
    max_count: int | None = None,
    progress: Callable[[int, TaskCounts], None] | None = None,
    jit: bool = False,
) -> RunSummary:
    """Run (or resume) a generation; ``progress(tasks_finished, counts)`` is called after each task. ``jit``: each
    worker compiles its OCP with the system C compiler before its first task (``JerkOptimalOcp(jit=True)``)."""
    settings.validate()
    if workers < 1:
        raise GenerationError(f"workers must be >= 1, got {workers}")
    if jit and scheduler is None:  # local workers: say so before any starts (remote ones say it from their task)
        from mp_rbfn.training.ocp import OcpBuildError, require_jit_compiler

        try:
            require_jit_compiler()
        except OcpBuildError as exc:
            raise GenerationError(str(exc)) from None
    out_dir = Path(out_dir)
    tasks = settings.tasks()
    out_dir.mkdir(parents=True, exist_ok=True)
    with _exclusive(out_dir):
        return _generate_locked(out_dir, settings, tasks, workers, scheduler, max_count, progress, jit)


def _generate_locked(
    out_dir: Path,
    settings: GeneratorSettings,
    tasks: list[Task],
    workers: int,
    scheduler: str | None,
    max_count: int | None,
    progress: Callable[[int, TaskCounts], None] | None,
    jit: bool = False,
) -> RunSummary:
    done = prepare_out_dir(out_dir, settings)
    pending = [t for t in tasks if t.name not in done]
    counts = TaskCounts()
    for name in sorted(done):
        counts.add(read_counts(out_dir, name))
    t0 = time.perf_counter()
    finished = len(tasks) - len(pending)
    if progress:
        progress(finished, counts)
    run_counts = TaskCounts()
    if pending and (max_count is None or counts.feasible < max_count):
        with make_executor(workers, scheduler) as (executor, slots):
            for name, payload, task_counts in _run_bounded(
                executor, pending, 2 * slots, lambda: max_count is not None and counts.feasible >= max_count, jit
            ):
                tc = TaskCounts(**task_counts)  # type: ignore[arg-type]
                write_shard(out_dir, name, payload, tc)
                counts.add(tc)
                run_counts.add(tc)
                finished += 1
                if progress:
                    progress(finished, counts)
    wall = time.perf_counter() - t0
    complete = len(shard_paths(out_dir)) == len(tasks)
    content_hash = write_manifest(
        out_dir, settings.to_json(), counts, settings.vehicle, run_wall_s=wall, complete=complete, max_count=max_count
    )
    return RunSummary(out_dir, counts, len(tasks), len(tasks) - len(pending), finished - (len(tasks) - len(pending)),
                      wall, content_hash)  # fmt: skip


def _run_bounded(
    executor: cf.Executor, tasks: list[Task], in_flight: int, stop: Callable[[], bool], jit: bool = False
) -> Iterator[tuple[str, bytes, dict[str, float]]]:
    """Submit tasks keeping at most ``in_flight`` outstanding; stop submitting once ``stop()``."""
    queue = list(reversed(tasks))
    running: set[cf.Future[tuple[str, bytes, dict[str, float]]]] = set()
    while queue or running:
        while queue and len(running) < in_flight and not stop():
            running.add(executor.submit(run_task, queue.pop(), jit))
        if not running:
            break
        done, running = cf.wait(running, return_when=cf.FIRST_COMPLETED)
        for fut in done:
            yield fut.result()
