"""Solving many independent queries on worker processes, each with its own OCP built once.

Every query is a cold ``mp_rbfn.training.ocp.solve_cold``: the solver from its initial guess, then (unless
``fallback=False``) the other solver where the first stalled next to a feasible point.
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mp_rbfn.kernel.contract import N_NODES
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile


@dataclass(frozen=True)
class BatchResult:
    """queries [N, 5], feasible [N], trajectories [N, 31, 5] (NaN where infeasible), and per-solve stats.

    ``attempt``: the attempt that found the solution ("fatrop", "ipopt-warm", "ipopt"; "" where infeasible);
    ``attempts``: how many solver runs the query took; ``solve_time_s`` and ``iterations`` sum over them.
    """

    queries: np.ndarray
    feasible: np.ndarray
    trajectories: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    solve_time_s: np.ndarray
    constraint_violation: np.ndarray
    attempt: np.ndarray
    attempts: np.ndarray
    accelerations: np.ndarray  # [N, 31] a(t) [m/s^2] of the OCP (NaN where infeasible)

    def as_npz_dict(self) -> dict[str, np.ndarray]:
        return {
            "queries": self.queries.astype(np.float32),
            "feasible": self.feasible,
            "trajectories": self.trajectories.astype(np.float32),
            "status": self.status,
            "iterations": self.iterations,
            "solve_time_s": self.solve_time_s,
            "constraint_violation": self.constraint_violation,
            "attempt": self.attempt,
            "attempts": self.attempts,
            "accelerations": self.accelerations.astype(np.float32),
        }


Row = tuple[bool, np.ndarray, str, int, float, float, str, int, np.ndarray]


def _solve_chunk(
    chunk: np.ndarray,
    solver: str,
    max_iter: int,
    fallback: bool,
    jit: bool = False,
    vehicle: VehicleProfile = PAPER,
    variant: str = "free-a0",
) -> list[Row]:
    from mp_rbfn.training.ocp import solve_cold

    out: list[Row] = []
    for q in chunk:
        s = solve_cold(q, solver, max_iter, fallback=fallback, jit=jit, vehicle=vehicle, variant=variant)
        attempt = s.attempt if s.feasible else ""
        out.append((s.feasible, s.trajectory(), s.status, s.iterations, s.solve_time_s, s.constraint_violation,
                    attempt, len(s.attempts), s.states[:, 5]))  # fmt: skip
    return out


def solve_batch(
    queries: np.ndarray,
    workers: int = 1,
    solver: str = "fatrop",
    max_iter: int = 100,
    progress: Callable[[int], None] | None = None,
    fallback: bool = True,
    jit: bool = False,
    vehicle: VehicleProfile = PAPER,
    variant: str = "free-a0",
) -> BatchResult:
    """Cold-start solve of every query (independent of order and of the number of workers); ``jit``: each worker
    compiles its OCP first (``JerkOptimalOcp``)."""
    n = len(queries)
    chunks = np.array_split(queries, max(1, min(n, workers * 8)))
    rows: list[Row] = []
    if workers == 1:
        for chunk in chunks:
            rows += _solve_chunk(chunk, solver, max_iter, fallback, jit, vehicle, variant)
            if progress:
                progress(len(chunk))
    else:
        solve = functools.partial(
            _solve_chunk, solver=solver, max_iter=max_iter, fallback=fallback, jit=jit, vehicle=vehicle, variant=variant
        )
        with cf.ProcessPoolExecutor(workers) as pool:
            for chunk, part in zip(chunks, pool.map(solve, chunks), strict=True):
                rows += part
                if progress:
                    progress(len(chunk))
    feasible = np.array([r[0] for r in rows], dtype=bool)
    traj = np.stack([r[1] for r in rows]) if rows else np.zeros((0, N_NODES, 5))
    traj[~feasible] = np.nan
    accel = np.stack([r[8] for r in rows]) if rows else np.zeros((0, N_NODES))
    accel[~feasible] = np.nan
    return BatchResult(
        queries=queries,
        feasible=feasible,
        trajectories=traj,
        status=np.array([r[2] for r in rows], dtype=str),
        iterations=np.array([r[3] for r in rows], dtype=np.int32),
        solve_time_s=np.array([r[4] for r in rows]),
        constraint_violation=np.array([r[5] for r in rows]),
        attempt=np.array([r[6] for r in rows], dtype="<U16"),
        attempts=np.array([r[7] for r in rows], dtype=np.int32),
        accelerations=accel,
    )
