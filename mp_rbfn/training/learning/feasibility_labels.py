"""The labelled queries the feasibility classifier learns from: which queries of a generated dataset are
feasible, which are not, and how negatives are drawn where generation recorded none.

It exists apart from the network (``feasibility_net``) because the labels are a statement about the OCP and the
dataset (``mp_rbfn.training.dataset.format``), not about any model: numpy only, no torch. The labels:

- feasible: every shard's ``queries``;
- infeasible at the boundary: every shard's ``infeasible_queries`` (the flood fill's one-cell boundary);
- infeasible away from it: the flood fill attempts every admissible 6-neighbour of a feasible cell, so a
  lattice cell without a feasible cell in its 3 x 3 x 3 neighbourhood is beyond the boundary. Points drawn
  at random in such cells of each task (same v0, delta0) are labelled infeasible;
- certainly infeasible: queries drawn from the off-grid distribution (``dataset.offgrid.sample_queries``, with
  seeds other than the test set's) that a sound necessary condition rejects (``domain.end_pose_admissible``).

Queries are (v0 m/s, delta0 rad, xf m, yf m, thetaf rad), ``mp_rbfn.kernel.contract.QUERY_FIELDS``, or in the a0
variant (v0, delta0, a0 m/s^2, xf, yf, thetaf): a task is then one (v0, delta0, a0) and its annulus ends at the
a0-dependent reach (``domain.reach_a0``). The end pose is always the last three fields. ``mirrored`` is their
image under y -> -y, which training adds for every query (a0 is unchanged by it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mp_rbfn.kernel.contract import QUERY_FIELDS, SamplingGrid, fields_of_width, r_max, r_min, variant_of
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.training.dataset.format import dataset_vehicle, shard_paths
from mp_rbfn.training.learning.feasibility import ClassifierConfig, FeasibilityError


@dataclass
class LabelledQueries:
    queries: np.ndarray  # float32 [M, F], F = 5 or 6 (``fields``)
    feasible: np.ndarray  # bool [M]
    task: np.ndarray  # int [M]: shard index, -1 for the off-grid screened draws
    source: np.ndarray  # int8 [M]: 0 feasible, 1 boundary, 2 beyond the boundary, 3 screened
    counts: dict[str, int] = field(default_factory=dict)
    vehicle: VehicleProfile = PAPER  # the profile the dataset was generated for
    fields: tuple[str, ...] = QUERY_FIELDS  # the dataset's query fields (its OCP variant's)


def _cells(q: np.ndarray, grid: SamplingGrid) -> np.ndarray:
    """Lattice cell (ix, iy, itheta) of end poses (the last three fields) jittered by at most half a step: [M, 3]."""
    return np.stack(
        [
            np.rint(q[:, -3] / grid.xf_step),
            np.rint(q[:, -2] / grid.yf_step),
            np.rint((q[:, -1] - grid.thetaf_min) / grid.thetaf_step),
        ],
        axis=1,
    ).astype(np.int64)


def _beyond_boundary(
    feasible: np.ndarray,
    start: np.ndarray,
    n: int,
    rng: np.random.Generator,
    grid: SamplingGrid,
    vehicle: VehicleProfile,
) -> np.ndarray:
    """Up to ``n`` queries of one task, ``start`` = (v0, delta0) or (v0, delta0, a0), in lattice cells without a
    feasible cell in their 3x3x3 neighbourhood (see the module docstring), half drawn like the off-grid set, half
    uniform in the annulus."""
    from mp_rbfn.training.dataset.domain import reach_a0

    v0 = float(start[0])
    lo = float(r_min(v0, vehicle))
    hi = float(r_max(v0, vehicle)) if len(start) == 2 else reach_a0(v0, float(start[2]), vehicle)
    half = n // 2
    s = rng.uniform(lo, hi, half)
    th = rng.uniform(grid.thetaf_min, grid.thetaf_max, half)
    off = rng.uniform(-0.3, 0.3, half) * s
    t = np.where(np.abs(th) < 1e-9, 1e-9, th)
    arc = np.stack([s * np.sin(t) / t - off * np.sin(th), s * (1 - np.cos(t)) / t + off * np.cos(th), th], axis=1)
    r = np.sqrt(rng.uniform(lo**2, hi**2, n - half))
    b = rng.uniform(-np.pi, np.pi, n - half)
    uni = np.stack([r * np.cos(b), r * np.sin(b), rng.uniform(grid.thetaf_min, grid.thetaf_max, n - half)], axis=1)
    ends = np.concatenate([arc, uni])
    q = np.concatenate([np.tile(start, (len(ends), 1)), ends], axis=1)
    radius = np.hypot(q[:, -3], q[:, -2])
    q = q[(radius >= lo) & (radius <= hi)]
    if len(feasible) == 0:
        return q
    cells, occupied = _cells(q, grid), _cells(feasible, grid)
    origin = occupied.min(axis=0) - 2
    shape = occupied.max(axis=0) - origin + 3
    mark = np.zeros(tuple(shape), dtype=bool)
    o = occupied - origin
    for dx in (-1, 0, 1):  # dilate the feasible cells by one cell in every direction
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                mark[o[:, 0] + dx, o[:, 1] + dy, o[:, 2] + dz] = True
    c = cells - origin
    inside = np.all((c >= 0) & (c < shape), axis=1)
    near = np.zeros(len(q), dtype=bool)
    near[inside] = mark[c[inside, 0], c[inside, 1], c[inside, 2]]
    return q[~near]


def screened_queries(
    n: int, vehicle: VehicleProfile, seeds: tuple[int, ...] = (11, 12, 13), variant: str = "free-a0"
) -> np.ndarray:
    """Off-grid draws for ``vehicle`` and ``variant`` (never a test set's seeds 0, 1 and 3) that a sound necessary
    condition rejects."""
    from mp_rbfn.training.dataset.domain import end_pose_admissible
    from mp_rbfn.training.dataset.offgrid import sample_queries

    per = max(1, n // len(seeds))
    q = np.concatenate([sample_queries(per, seed, vehicle, variant) for seed in seeds])
    return q[~end_pose_admissible(q, vehicle)]


def labelled_queries(data_dir: Path, config: ClassifierConfig, grid: SamplingGrid | None = None) -> LabelledQueries:
    """All labelled queries of a dataset directory (its shards), see the module docstring."""
    grid = grid or SamplingGrid()
    vehicle = dataset_vehicle(Path(data_dir))
    rng = np.random.default_rng([config.seed, 7])
    parts: list[tuple[np.ndarray, bool, int, int]] = []
    paths = shard_paths(Path(data_dir))
    if not paths:
        raise FeasibilityError(f"{data_dir} holds no shards (mp-rbfn generate --out {data_dir})")
    fields: tuple[str, ...] | None = None
    for index, path in enumerate(paths):
        with np.load(path) as shard:
            good, bad = shard["queries"].astype(np.float64), shard["infeasible_queries"].astype(np.float64)
        start = good if len(good) else bad
        if len(start) == 0:
            continue
        fields = fields or fields_of_width(start.shape[1])
        parts += [(good, True, index, 0), (bad, False, index, 1)]
        beyond = _beyond_boundary(good, start[0, :-3], config.synthetic_per_task, rng, grid, vehicle)
        parts.append((beyond, False, index, 2))
    fields = fields or QUERY_FIELDS
    if config.screened_draws:
        parts.append((screened_queries(config.screened_draws, vehicle, variant=variant_of(fields)), False, -1, 3))
    queries = np.concatenate([p[0] for p in parts]).astype(np.float32)
    feasible = np.concatenate([np.full(len(p[0]), p[1]) for p in parts])
    task = np.concatenate([np.full(len(p[0]), p[2]) for p in parts])
    source = np.concatenate([np.full(len(p[0]), p[3], dtype=np.int8) for p in parts])
    names = ("feasible", "boundary", "beyond_boundary", "screened")
    counts = {name: int((source == i).sum()) for i, name in enumerate(names)}
    counts["tasks"] = len(paths)
    if not feasible.any() or feasible.all():
        raise FeasibilityError(f"{data_dir}: need both feasible and infeasible queries, got {counts}")
    return LabelledQueries(queries, feasible, task, source, counts, vehicle, fields)


def mirrored(q: np.ndarray) -> np.ndarray:
    """(v0, delta0, [a0,] xf, yf, thetaf) -> (v0, -delta0, [a0,] xf, -yf, -thetaf): the OCP is symmetric in y."""
    out = q.copy()
    out[:, [1, -2, -1]] *= -1
    return out
