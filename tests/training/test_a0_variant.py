"""The a0 variant of the OCP (SPEC "Initial acceleration"): a(0) = a0 fixed, its screens sound, its data six wide."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.kernel.contract import SamplingGrid, initial_acceleration_range, initial_gg_use, r_max
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.training.dataset.domain import end_pose_admissible, reach_a0, task_grid
from mp_rbfn.training.dataset.floodfill import seed_points
from mp_rbfn.training.dataset.format import load_dataset
from mp_rbfn.training.dataset.generate import GeneratorSettings, generate
from mp_rbfn.training.dataset.offgrid import build_testset, offgrid_variant, sample_queries
from mp_rbfn.training.ocp import IA, JerkOptimalOcp, solve_cold
from mp_rbfn.training.paper.offgrid import GOALS_A0, score

GRID = SamplingGrid()


@pytest.fixture(scope="module")
def ocp() -> JerkOptimalOcp:
    return JerkOptimalOcp("fatrop", PAPER, variant="a0")


def test_the_a0_variant_fixes_a_at_both_ends_and_costs_at_least_the_free_optimum(ocp: JerkOptimalOcp) -> None:
    free = solve_cold(np.array([10.0, 0.0, 30.0, 2.0, 0.16]))
    assert free.feasible
    for a0 in (-3.0, 0.0, 2.0):
        sol = ocp.solve(np.array([10.0, 0.0, a0, 30.0, 2.0, 0.16]))
        assert sol.feasible and abs(sol.states[0, IA] - a0) < 1e-12 and abs(sol.states[-1, IA]) < 1e-12
        assert sol.cost >= free.cost - 1e-9  # the free variant is a relaxation of this one
    same = ocp.solve(np.array([10.0, 0.0, free.states[0, IA], 30.0, 2.0, 0.16]))
    assert same.cost == pytest.approx(free.cost, rel=1e-5)  # a0 at the free optimum's a(0): the same optimum
    assert ocp.solve(np.array([10.0, 0.0, -3.0, 30.0, 2.0, 0.16])).cost > 5 * free.cost


def test_the_ellipse_at_t0_bounds_a0() -> None:
    lo, hi = initial_acceleration_range(10.0, 0.0, PAPER)
    assert lo == -11.5 and hi == pytest.approx(11.5 * 7.4 / 10.0)  # power-limited above v_switch
    lo, hi = initial_acceleration_range(10.0, 0.1, PAPER)
    assert float(initial_gg_use(10.0, 0.1, hi, PAPER)) == pytest.approx(1.0)
    assert float(initial_gg_use(10.0, 0.1, lo, PAPER)) == pytest.approx(1.0)
    assert np.isnan(initial_acceleration_range(28.0, 0.1, PAPER)[0])  # not even a0 = 0 fits


@pytest.mark.parametrize(("v0", "delta0", "a0"), [(10.0, 0.0, -8.0), (20.0, 0.0, -6.0), (4.0, 0.3, 7.0)])
def test_points_only_the_a0_screens_reject_are_infeasible(
    ocp: JerkOptimalOcp, v0: float, delta0: float, a0: float
) -> None:
    """The a0-dependent reach and heading bounds reject more than the paper's screens; probe those extra points
    nearest to what is reachable (arc ends of every layer, as tests/training/test_domain.py does) with the OCP."""
    free, fixed = task_grid(v0, delta0, GRID, PAPER), task_grid(v0, delta0, GRID, PAPER, a0=a0)
    extra = free.admissible & ~fixed.admissible
    assert extra.any(), "the a0 screens must reject something the paper's keep"
    probes = []
    relaxed = replace(fixed, admissible=extra)
    for k in range(fixed.thetaf.size):
        probes += [fixed.query(*point) for point in seed_points(relaxed, k)[:2]]
    assert probes
    for query in probes:
        assert not ocp.solve(query).feasible, f"the a0 screens rejected a solvable query {query.tolist()}"
    assert reach_a0(v0, a0, PAPER) < float(r_max(v0, PAPER))  # tighter than the annulus, which starts at a_max


def test_random_feasible_a0_queries_pass_every_screen(ocp: JerkOptimalOcp) -> None:
    rng = np.random.default_rng(4)
    n, passed = 0, 0
    for _ in range(60):
        v0, delta0 = rng.uniform(1, 25), rng.uniform(-0.1, 0.1)
        lo, hi = initial_acceleration_range(v0, delta0, PAPER)
        if not np.isfinite(lo):
            continue
        a0 = rng.uniform(lo, hi)
        radius, bearing, thetaf = rng.uniform(0.5, 1.1) * v0 * 3, rng.uniform(-0.4, 0.4), rng.uniform(-0.8, 0.8)
        query = np.array([v0, delta0, a0, radius * np.cos(bearing), radius * np.sin(bearing), thetaf])
        if ocp.solve(query).feasible:
            n += 1
            passed += int(end_pose_admissible(query[None], PAPER)[0])
    assert n >= 10 and passed == n


def test_an_a0_dataset_is_six_wide_and_starts_at_a0(tmp_path: Path) -> None:
    settings = GeneratorSettings.for_preset("continuous", variant="a0", accel_count=2, v0_range=(7.9, 8.3),
                                            thetaf_range=(-0.2, 0.2), fraction=0.04)  # fmt: skip
    assert "variant" in settings.to_json() and "variant" not in GeneratorSettings.for_preset("continuous").to_json()
    generate(tmp_path, settings, workers=1)
    data = load_dataset(tmp_path)
    assert data["queries"].shape[1] == 6 and len(data["queries"]) > 20
    np.testing.assert_allclose(data["accelerations"][:, 0], data["queries"][:, 2], atol=1e-5)
    np.testing.assert_allclose(data["accelerations"][:, -1], 0.0, atol=1e-6)
    np.testing.assert_allclose(data["trajectories"][:, -1, [0, 1, 4]], data["queries"][:, 3:], atol=1e-4)


def test_the_off_grid_a0_draw_keeps_the_paper_draw_and_spreads_a0_over_the_ellipse() -> None:
    paper, a0 = sample_queries(3000, seed=4), sample_queries(3000, seed=4, variant="a0")
    assert a0.shape == (3000, 6)
    np.testing.assert_array_equal(a0[:, [0, 1, 3, 4, 5]], paper)  # the same five fields as the paper's draw
    lo, hi = initial_acceleration_range(a0[:, 0], a0[:, 1], PAPER)
    assert np.all(a0[:, 2] >= lo) and np.all(a0[:, 2] <= hi)
    assert np.all(initial_gg_use(a0[:, 0], a0[:, 1], a0[:, 2], PAPER) <= 1.0)
    share = (a0[:, 2] - lo) / (hi - lo)  # where in its admissible range each a0 lies: spread over all of it
    assert np.histogram(share, bins=5, range=(0, 1))[0].min() > 3000 / 5 * 0.8


def test_an_a0_test_set_is_solved_with_a0_fixed_and_scored_against_the_a0_goals() -> None:
    arrays = build_testset(30, seed=8, variant="a0")
    assert str(arrays["variant"]) == "a0" and arrays["queries"].shape[1] == 6 and len(arrays["queries"]) >= 3
    np.testing.assert_allclose(arrays["accelerations"][:, 0], arrays["queries"][:, 2], atol=1e-5)
    assert offgrid_variant(arrays) == "a0" and offgrid_variant({"queries": arrays["queries"]}) == "free-a0"
    truth = arrays["trajectories"]
    off = truth + np.array([0.11, 0.0, 0.0, 0.0, 0.0], np.float32)  # 0.11 m off in x at every sample
    report = score(arrays["queries"], truth, off, np.ones(len(truth), bool), "a0")
    assert report["goals"] == GOALS_A0 and report["goals_met"]["position_m"]  # 0.11 m: inside 0.12, not 0.10
    assert not score(arrays["queries"], truth, off, np.ones(len(truth), bool))["goals_met"]["position_m"]


def test_the_off_grid_report_scores_an_a0_model_on_an_a0_set_only(tmp_path: Path) -> None:
    from mp_rbfn.training.learning.config import TrainingError
    from mp_rbfn.training.paper.offgrid import evaluate_version, report_markdown
    from tests.service.conftest import publish_small

    publish_small(tmp_path, seed=2, name="mp-rbfn-a0", variant="a0", weight_std=0.0)
    arrays = build_testset(20, seed=9, variant="a0")
    report = evaluate_version(tmp_path, "mp-rbfn-a0", 1, arrays)
    assert report["goals"] == GOALS_A0 and "accelerations" in report
    assert report["accelerations"]["acceleration_end_max_abs_m_s2"] == 0.0  # a(T) = 0 by construction
    assert "<= 0.12 (bands <= 0.18)" in report_markdown([report], arrays, "mp-rbfn offgrid", "2026-12-20")
    with pytest.raises(TrainingError, match="testset --variant a0"):
        evaluate_version(tmp_path, "mp-rbfn-a0", 1, {**arrays, "variant": np.array("free-a0")})
