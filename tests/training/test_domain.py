"""The necessary conditions never skip a point the OCP solves, and the flood fill finds the feasible set.

Both are checked on samples by real cold-start solves with generous iteration caps.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mp_rbfn.kernel.contract import SamplingGrid, initial_state_admissible, r_max, r_min
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.training.dataset.domain import heading_bounds, task_grid
from mp_rbfn.training.dataset.floodfill import flood_fill, seed_points
from mp_rbfn.training.ocp import JerkOptimalOcp

GRID = SamplingGrid()


@pytest.fixture(scope="module")
def ocp() -> JerkOptimalOcp:
    return JerkOptimalOcp("fatrop", max_iter=300)


def test_domain_matches_the_paper_grid() -> None:
    assert GRID.v0_values().size == 29 and GRID.delta0_values().size == 21 and GRID.thetaf_values().size == 21
    assert r_min(28.0, vehicle=PAPER) == pytest.approx(28.0**2 / 23.0)
    t1 = 28.0 / 11.5  # full acceleration from standstill reaches v_max before T, then cruises
    assert r_max(0.0, vehicle=PAPER) == pytest.approx(0.5 * 11.5 * t1**2 + 28.0 * (3.0 - t1))
    assert r_max(28.0, vehicle=PAPER) == pytest.approx(84.0)  # already at v_max: cruising
    tg = task_grid(10.0, 0.0, GRID, vehicle=PAPER)
    xf = tg.ix[:, None] * 3.0
    yf = tg.iy[None, :] * 1.0
    radius = np.hypot(xf, yf)[tg.candidate[:, :, 0]]
    assert radius.min() >= r_min(10.0, vehicle=PAPER) - 1e-9 and radius.max() <= r_max(10.0, vehicle=PAPER) + 1e-9


def test_screens_reject_the_initial_state_only_when_node_zero_is_infeasible() -> None:
    assert initial_state_admissible(28.0, 0.0, vehicle=PAPER)
    assert not initial_state_admissible(28.0, 0.1, vehicle=PAPER)  # 28^2 tan(0.1) / 2.6 = 30 m/s^2 > 4.9
    assert initial_state_admissible(3.0, 0.9, vehicle=PAPER)


def _rejected_probes(v0: float, delta0: float) -> list[np.ndarray]:
    """For every rejected thetaf layer, the endpoints most likely to be reachable (arc ends)."""
    tg = task_grid(v0, delta0, GRID, vehicle=PAPER)
    relaxed = replace(tg, admissible=tg.candidate & ~tg.admissible)
    probes = []
    for k in range(tg.thetaf.size):
        for point in seed_points(relaxed, k)[:2]:
            probes.append(tg.query(*point))
    return probes


@pytest.mark.parametrize(
    "v0, delta0", [(28.0, 0.0), (24.0, 0.05), (12.0, 0.2), (6.0, 0.9), (2.0, -1.0), (1.0, 0.5), (3.0, -0.8)]
)
def test_screened_out_points_are_infeasible(ocp: JerkOptimalOcp, v0: float, delta0: float) -> None:
    probes = _rejected_probes(v0, delta0)
    assert probes, "the sample must contain rejected points"
    for query in probes:
        sol = ocp.solve(query)
        assert not sol.feasible, f"screen rejected a solvable query {query.tolist()}"


def test_heading_bound_is_wide_at_low_speed_and_narrow_at_high_speed() -> None:
    lo_slow, hi_slow = heading_bounds(5.0, 0.0, vehicle=PAPER)
    lo_fast, hi_fast = heading_bounds(28.0, 0.0, vehicle=PAPER)
    assert hi_slow > 1.6 and lo_slow < -1.6
    assert hi_fast < 1.6 and lo_fast > -1.6
    _, hi_right = heading_bounds(3.0, -0.8, vehicle=PAPER)
    assert hi_right < hi_slow  # starting with a right turn, less left turn is reachable


def test_flood_fill_finds_the_feasible_set_of_a_layer(ocp: JerkOptimalOcp) -> None:
    tg = task_grid(6.0, 0.1, GRID, vehicle=PAPER)
    k = int(np.argmin(np.abs(tg.thetaf - 0.32)))
    keep = np.zeros(tg.thetaf.size, bool)
    keep[k] = True
    tg.candidate[:, :, ~keep] = False
    tg.admissible[:, :, ~keep] = False
    result, attempted = flood_fill(JerkOptimalOcp("fatrop"), tg)
    found = {tuple(np.round(q, 6)) for q in result.feasible_queries}
    assert len(found) > 50

    rng = np.random.default_rng(0)
    unreached = np.argwhere(tg.candidate & ~attempted)
    sample = unreached[rng.choice(len(unreached), size=min(250, len(unreached)), replace=False)]
    boundary = [np.asarray(q) for q in result.infeasible_queries]
    cold_feasible = set()
    for query in [tg.query(*p) for p in sample] + boundary:
        if ocp.solve(query).feasible:
            cold_feasible.add(tuple(np.round(query, 6)))
    missed = cold_feasible - found
    # Cold solves with 300 iterations may rescue a few boundary points the flood's capped solves gave up on.
    assert len(missed) <= 0.02 * len(found | cold_feasible), sorted(missed)[:5]
