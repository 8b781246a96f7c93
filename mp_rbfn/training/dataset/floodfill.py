"""Solve one (v0, delta0) task of the grid by growing the feasible set outward from solved points.

Grid points are the lattice (xf index, yf index, thetaf index). A point is attempted only when it is
admissible (passes ``mp_rbfn.training.dataset.domain``'s necessary conditions) and a 6-neighbour was solved
feasibly; its solve is warm-started from that neighbour's solution, shifted to the new end pose.
Infeasible points are not expanded, so the infeasible solves are the one-cell boundary of the
feasible set instead of its whole complement. Each thetaf layer also gets heuristic seeds (arc
endpoints), so that a layer the flood does not reach through its neighbours is still explored.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from mp_rbfn.kernel.contract import HORIZON_S, TIME_GRID
from mp_rbfn.training.dataset.domain import TaskGrid
from mp_rbfn.training.ocp import ITHETA, IX, IY, JerkOptimalOcp, Solution

_NEIGHBOURS = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))
_TIME_FRACTION = TIME_GRID / HORIZON_S  # [31], 0 .. 1


@dataclass
class FloodResult:
    """Per-task output. Arrays grow in solve order; the order is deterministic."""

    feasible_queries: list[np.ndarray] = field(default_factory=list)
    trajectories: list[np.ndarray] = field(default_factory=list)  # each [31, 5] served order
    accelerations: list[np.ndarray] = field(default_factory=list)  # each [31], a(t) [m/s^2]
    costs: list[float] = field(default_factory=list)
    infeasible_queries: list[np.ndarray] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    solve_time_s: float = 0.0
    feasible_solve_time_s: float = 0.0

    def record(self, sol: Solution) -> None:
        self.iterations.append(sol.iterations)
        self.solve_time_s += sol.solve_time_s
        if sol.feasible:
            self.feasible_solve_time_s += sol.solve_time_s
            self.feasible_queries.append(sol.query)
            self.trajectories.append(sol.trajectory())
            self.accelerations.append(sol.states[:, 5])
            self.costs.append(sol.cost)
        else:
            self.infeasible_queries.append(sol.query)


def shifted_warm_start(ocp: JerkOptimalOcp, parent: Solution, query: np.ndarray) -> Solution:
    """The parent's solution with x, y, theta bent linearly in time onto the new end pose."""
    primal = parent.primal.copy()
    delta_end = query[-3:] - parent.query[-3:]  # [dxf, dyf, dthetaf]: the last three of either variant
    for col, d in zip((IX, IY, ITHETA), delta_end, strict=True):
        primal[ocp.state_index[:, col]] += d * _TIME_FRACTION
    return replace(parent, primal=primal)


def seed_points(grid: TaskGrid, k: int) -> list[tuple[int, int, int]]:
    """Heuristic seeds of thetaf layer k: end points of circular arcs turning by thetaf, for a few
    path lengths between the annulus radii, snapped to the nearest admissible lattice point."""
    layer = grid.admissible[:, :, k]
    if not layer.any():
        return []
    ii, jj = np.nonzero(layer)
    xs, ys = grid.ix[ii] * grid.xf_step, grid.iy[jj] * grid.yf_step
    theta = float(grid.thetaf[k])
    radius = np.hypot(xs, ys)
    lengths = [grid.v0 * HORIZON_S, float(np.median(radius)), float(radius.min() + 0.25 * np.ptp(radius))]
    seeds: list[tuple[int, int, int]] = []
    for s in lengths:
        s = float(np.clip(s, radius.min(), radius.max()))
        if abs(theta) > 1e-6:
            x_end, y_end = s * np.sin(theta) / theta, s * (1 - np.cos(theta)) / theta
        else:
            x_end, y_end = s, 0.0
        n = int(np.argmin((xs - x_end) ** 2 + (ys - y_end) ** 2))
        point = (int(ii[n]), int(jj[n]), k)
        if point not in seeds:
            seeds.append(point)
    return seeds


def flood_fill(ocp: JerkOptimalOcp, grid: TaskGrid) -> tuple[FloodResult, np.ndarray]:
    """Solve the task; returns the result and the [n_x, n_y, n_theta] mask of attempted points."""
    result = FloodResult()
    attempted = np.zeros_like(grid.admissible)
    feasible = np.zeros_like(grid.admissible)
    shape = grid.admissible.shape
    # Layers in order of |thetaf|, small turns first: their seeds succeed most often.
    layer_order = np.argsort(np.abs(grid.thetaf), kind="stable")
    queue: deque[tuple[tuple[int, int, int], Solution | None]] = deque()
    for k in layer_order:
        if feasible[:, :, k].any():
            continue  # reached through a neighbouring layer
        for seed in seed_points(grid, int(k)):
            if attempted[seed]:
                continue
            attempted[seed] = True
            queue.append((seed, None))
            _drain(ocp, grid, queue, attempted, feasible, shape, result)
            if feasible[:, :, k].any():
                break
    return result, attempted


def _drain(
    ocp: JerkOptimalOcp,
    grid: TaskGrid,
    queue: deque[tuple[tuple[int, int, int], Solution | None]],
    attempted: np.ndarray,
    feasible: np.ndarray,
    shape: tuple[int, ...],
    result: FloodResult,
) -> None:
    """Breadth-first growth from the queued points until no feasible point has unvisited neighbours."""
    while queue:
        point, parent = queue.popleft()
        query = grid.query(*point)
        warm = shifted_warm_start(ocp, parent, query) if parent is not None else None
        # No cold retry when a warm start fails: measured, it rescued 0.3% of the boundary points
        # at twice the cost of every infeasible one (docs/benchmarks.md).
        sol = ocp.solve(query, warm_start=warm)
        result.record(sol)
        if not sol.feasible:
            continue
        feasible[point] = True
        i, j, k = point
        for di, dj, dk in _NEIGHBOURS:
            key = (i + di, j + dj, k + dk)
            if not (0 <= key[0] < shape[0] and 0 <= key[1] < shape[1] and 0 <= key[2] < shape[2]):
                continue
            if grid.admissible[key] and not attempted[key]:
                attempted[key] = True
                queue.append((key, sol))
