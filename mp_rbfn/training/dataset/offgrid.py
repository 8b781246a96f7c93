"""The off-grid test set: OCP solutions of queries drawn at random over the continuous domain.

Independent of the training generator (no lattice, no flood fill, no warm starts): every query is drawn
from the distribution below and solved cold. Planners sample end poses along their path, so the end pose
is drawn in path coordinates:

- v0 ~ U[0, v_max] m/s;
- delta0 such that the lateral acceleration v0^2 tan(delta0) / l_wb is uniform over +-a_max_lat (capped
  by |delta0| <= delta_max at low speed);
- thetaf ~ U[-1.6, 1.6] rad, the arc length s ~ U[r_min(v0), r_max(v0)] (paper eqs. 16-17), and a
  lateral offset e ~ U[-0.15 s, 0.15 s] from the end of the circular arc of length s turning by thetaf;
- a0 variant only: a0 ~ U over 99.5 % of what the g-g ellipse admits at t = 0 for (v0, delta0)
  (``initial_acceleration_range``), drawn from its own stream, so the five other fields are the paper draw's.

Queries that fail a sound necessary condition (``mp_rbfn.training.dataset.domain.end_pose_admissible``) are recorded as
``screened`` (certainly infeasible) without a solve. The rest are solved with fatrop from its cold
initial guess; feasible and infeasible queries are both kept, so the set also measures a feasibility
classifier.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from mp_rbfn.kernel.atomic import atomic_write_bytes, npz_bytes
from mp_rbfn.kernel.contract import initial_acceleration_range, initial_steering_limit, query_fields, r_max, r_min
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.training.dataset.domain import A0_RANGE_SHARE, end_pose_admissible

THETAF_RANGE_RAD = 1.6
LATERAL_OFFSET_REL = 0.15  # e ~ U[-0.15 s, 0.15 s]
TESTSET_MAX_ITER = 100  # cold solves: more iterations than generation's warm-started 35


def sample_queries(n: int, seed: int, vehicle: VehicleProfile = PAPER, variant: str = "free-a0") -> np.ndarray:
    """``n`` queries [n, 5] (a0 variant: [n, 6], a0 third) float64 from the off-grid distribution of the module
    docstring, for ``vehicle``."""
    rng = np.random.default_rng([seed, 2026])
    v0 = rng.uniform(0.0, vehicle.v_max_m_s, n)
    unit = rng.uniform(-1.0, 1.0, n)
    tan_edge = np.tan(initial_steering_limit(v0, vehicle))
    delta0 = np.arctan(unit * tan_edge)
    s = rng.uniform(r_min(v0, vehicle), r_max(v0, vehicle))  # [n] m
    thetaf = rng.uniform(-THETAF_RANGE_RAD, THETAF_RANGE_RAD, n)
    offset = rng.uniform(-LATERAL_OFFSET_REL, LATERAL_OFFSET_REL, n) * s
    th = np.where(np.abs(thetaf) < 1e-9, 1e-9, thetaf)
    arc_x, arc_y = s * np.sin(th) / th, s * (1.0 - np.cos(th)) / th
    xf = arc_x - offset * np.sin(thetaf)
    yf = arc_y + offset * np.cos(thetaf)
    if "a0" not in query_fields(variant):  # (an unknown variant: query_fields' ValueError)
        return np.stack([v0, delta0, xf, yf, thetaf], axis=1)
    lo, hi = initial_acceleration_range(v0, delta0, vehicle)  # [n] m/s^2; real: |a_lat0| is within its limit
    a0 = np.random.default_rng([seed, 2026, 6]).uniform(A0_RANGE_SHARE * lo, A0_RANGE_SHARE * hi)
    return np.stack([v0, delta0, a0, xf, yf, thetaf], axis=1)


def build_testset(
    n_candidates: int,
    seed: int = 0,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
    vehicle: VehicleProfile = PAPER,
    variant: str = "free-a0",
) -> dict[str, np.ndarray]:
    """Draw, screen and solve ``n_candidates`` queries for ``vehicle`` and the OCP ``variant``; returns the arrays
    of the test-set file."""
    from mp_rbfn.training.dataset.batch import solve_batch

    queries = sample_queries(n_candidates, seed, vehicle, variant)
    admissible = end_pose_admissible(queries, vehicle)
    solved = solve_batch(
        queries[admissible], workers=workers, max_iter=TESTSET_MAX_ITER, progress=progress, vehicle=vehicle,
        variant=variant,
    )  # fmt: skip
    feasible = solved.feasible
    return {
        "queries": solved.queries[feasible].astype(np.float32),  # [F, 5] (a0 variant: [F, 6])
        "trajectories": solved.trajectories[feasible].astype(np.float32),  # [F, 31, 5]
        "accelerations": solved.accelerations[feasible].astype(np.float32),  # [F, 31] the OCP's a(t)
        "infeasible_queries": solved.queries[~feasible].astype(np.float32),  # solved, no solution
        "screened_queries": queries[~admissible].astype(np.float32),  # fail a necessary condition
        "seed": np.array(seed),
        "n_candidates": np.array(n_candidates),
        "vehicle": np.array(vehicle.name),  # the profile the queries were drawn and solved for
        "variant": np.array(variant),  # the OCP they were solved with (sets before it are the paper's)
    }


def with_accelerations(
    testset: dict[str, np.ndarray], workers: int = 1, progress: Callable[[int], None] | None = None
) -> tuple[dict[str, np.ndarray], float]:
    """A test set made before test sets kept a(t), with the OCP's a(t) [F, 31] of its feasible queries: each solved
    cold again exactly as ``build_testset`` did, for the set's own vehicle. Returns (the new arrays, the largest
    difference of any re-solved trajectory state from the stored one: the check that it is the same solution).
    Raises ValueError when a stored feasible query no longer solves."""
    from mp_rbfn.kernel.vehicle import built_in
    from mp_rbfn.training.dataset.batch import solve_batch

    vehicle = built_in(str(testset.get("vehicle", "paper")))
    queries = np.asarray(testset["queries"], dtype=np.float64)
    solved = solve_batch(queries, workers=workers, max_iter=TESTSET_MAX_ITER, progress=progress, vehicle=vehicle,
                         variant=offgrid_variant(testset))  # fmt: skip
    if not solved.feasible.all():
        raise ValueError(f"{int((~solved.feasible).sum())} of the stored feasible queries do not solve again")
    gap = float(np.abs(solved.trajectories - testset["trajectories"]).max()) if len(queries) else 0.0
    return {**testset, "accelerations": solved.accelerations.astype(np.float32)}, gap


def write_testset(path: Path, arrays: dict[str, np.ndarray]) -> None:
    atomic_write_bytes(Path(path), npz_bytes(arrays, compressed=True))


def load_testset(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def offgrid_variant(testset: dict[str, np.ndarray]) -> str:
    """The OCP variant a test set was solved with ("free-a0" for sets from before the a0 variant)."""
    return str(testset.get("variant", "free-a0"))
