"""The kernel's sampling grid, annulus radii, steering support and query validation, against the SPEC's numbers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mp_rbfn.kernel.contract import (
    QUERY_FIELDS,
    QUERY_FIELDS_A0,
    SamplingGrid,
    initial_state_admissible,
    initial_steering_limit,
    lateral_acceleration,
    r_max,
    r_min,
    steering_support,
    validate_queries,
    within_steering_support,
)
from mp_rbfn.kernel.errors import InvalidQueryError
from mp_rbfn.kernel.vehicle import PAPER


def test_the_paper_grid_has_the_spec_counts_and_no_drift() -> None:
    grid = SamplingGrid()
    np.testing.assert_array_equal(grid.v0_values(), np.arange(29.0))
    d = grid.delta0_values()
    assert d.size == 21 and d[0] == -1.0 and d[-1] == 1.0 and d[10] == 0.0 and d[13] == 0.3  # rounded exactly
    t = grid.thetaf_values()
    assert t.size == 21 and t[0] == -1.6 and t[-1] == 1.6 and t[11] == 0.16
    assert SamplingGrid(v0_min=2.0, v0_max=5.0, v0_step=1.5).v0_values().tolist() == [2.0, 3.5, 5.0]
    assert SamplingGrid(v0_min=0.0, v0_max=0.3, v0_step=0.1).v0_values().tolist() == [0.0, 0.1, 0.2, 0.3]
    assert SamplingGrid(v0_min=0.0, v0_max=0.29, v0_step=0.1).v0_values().tolist() == [0.0, 0.1, 0.2]
    assert grid.as_dict()["xf_step"] == 3.0 and grid.as_dict()["yf_step"] == 1.0
    assert PAPER.as_dict()["wheelbase_m"] == 2.6 and len(PAPER.as_dict()) == 12  # the name and 11 numbers


def test_lateral_acceleration_takes_the_vehicle_wheelbase() -> None:
    assert lateral_acceleration(10.0, 0.1, dataclasses.replace(PAPER, wheelbase_m=5.2)) == pytest.approx(
        100 * np.tan(0.1) / 5.2
    )
    assert lateral_acceleration(10.0, -0.1, vehicle=PAPER) == pytest.approx(-100 * np.tan(0.1) / 2.6)


LIMITS = [
    (0.0, 1.0),
    (2.0, 1.0),
    (3.0, float(np.arctan(4.9 * 2.6 / 9))),
    (10.0, float(np.arctan(4.9 * 2.6 / 100))),
    (28.0, float(np.arctan(4.9 * 2.6 / 784))),
]


@pytest.mark.parametrize(("v0", "want"), LIMITS)
def test_the_initial_steering_limit_values(v0: float, want: float) -> None:
    assert float(initial_steering_limit(v0, vehicle=PAPER)) == pytest.approx(want, rel=1e-12)


def test_the_initial_steering_limit_takes_the_vehicle() -> None:
    slow = dataclasses.replace(PAPER, a_max_lat_m_s2=1.0, delta_max_rad=0.5)
    assert float(initial_steering_limit(10.0, slow)) == pytest.approx(np.arctan(2.6 / 100))
    assert float(initial_steering_limit(1.0, slow)) == 0.5
    assert initial_steering_limit(np.array([0.0, 10.0]), vehicle=PAPER).shape == (2,)


def test_initial_admissibility_edges_and_vehicle() -> None:
    assert initial_state_admissible(0.0, 1.0 * (1 + 5e-10), vehicle=PAPER) and not initial_state_admissible(
        0.0, 1.0 * (1 + 5e-9), vehicle=PAPER
    )
    assert initial_state_admissible(0.0, -1.0, vehicle=PAPER) and not initial_state_admissible(
        0.0, -1.0001, vehicle=PAPER
    )
    v0 = 10.0
    edge = float(np.arctan(4.9 * 2.6 / v0**2))
    assert initial_state_admissible(v0, -edge, vehicle=PAPER) and not initial_state_admissible(
        v0, -edge * (1 + 1e-6), vehicle=PAPER
    )
    assert initial_state_admissible(v0, edge * (1 + 1e-10), vehicle=PAPER)
    wide = dataclasses.replace(PAPER, delta_max_rad=1.2)
    assert initial_state_admissible(0.0, 1.1, wide) and not initial_state_admissible(0.0, 1.1, vehicle=PAPER)
    assert not initial_state_admissible(v0, edge, dataclasses.replace(PAPER, a_max_lat_m_s2=4.0))
    # beyond the steering bound the tangent is taken at the bound: 1.2 rad at 2 m/s is out through the bound alone
    assert not initial_state_admissible(2.0, 1.2, vehicle=PAPER)
    assert initial_state_admissible(np.array([0.0, 30.0]), np.array([0.5, 0.5]), vehicle=PAPER).tolist() == [
        True,
        False,
    ]


@pytest.mark.parametrize(("v0", "want"), [(0.0, 0.0), (11.5, 11.5**2 / 23.0), (23.0, 23.0)])
def test_r_min_is_the_full_braking_distance(v0: float, want: float) -> None:
    assert float(r_min(v0, vehicle=PAPER)) == pytest.approx(want)
    assert float(r_min(v0, dataclasses.replace(PAPER, a_min_m_s2=-5.75))) == pytest.approx(2 * want)


def test_r_max_accelerates_until_v_max_then_cruises() -> None:
    # 0 m/s: a_bar = 11.5 (below v_s = 7.4 the full a_max), v_max reached after 28 / 11.5 s, then cruise
    t1 = 28.0 / 11.5
    assert float(r_max(0.0, vehicle=PAPER)) == pytest.approx(0.5 * 11.5 * t1**2 + 28.0 * (3.0 - t1))
    # 14.8 m/s: a_bar = 11.5 * 7.4 / 14.8 = 5.75, t1 = 13.2 / 5.75 < 3
    t1 = 13.2 / 5.75
    assert float(r_max(14.8, vehicle=PAPER)) == pytest.approx(14.8 * t1 + 0.5 * 5.75 * t1**2 + 28.0 * (3.0 - t1))
    assert float(r_max(28.0, vehicle=PAPER)) == pytest.approx(84.0)
    # never reaching v_max inside the horizon: v0 T + a T^2 / 2
    assert float(r_max(1.0, horizon_s=1.0, vehicle=PAPER)) == pytest.approx(1.0 + 0.5 * 11.5)
    slow = dataclasses.replace(PAPER, v_max_m_s=10.0, a_max_long_m_s2=1.0, v_switch_m_s=20.0)
    assert float(r_max(5.0, slow)) == pytest.approx(5.0 * 3 + 0.5 * 9.0)
    assert float(r_max(9.0, slow)) == pytest.approx(9.0 + 0.5 + 10.0 * 2.0)


def test_steering_support_bins_and_empty_bins() -> None:
    q = np.zeros((3, 5))
    q[:, 0] = [0.2, 0.4, 27.9]
    q[:, 1] = [-0.1234567, 0.25, 0.0]
    support = steering_support(q)
    assert support["v0_bin_m_s"] == 0.5
    lo, hi = support["delta0_min_rad"], support["delta0_max_rad"]
    assert isinstance(lo, list) and isinstance(hi, list) and len(lo) == len(hi) == 56
    assert lo[0] == -0.123457 and hi[0] == 0.25 and lo[55] == 0.0 and hi[55] == 0.0
    assert all(v is None for v in lo[1:55]) and all(v is None for v in hi[1:55])
    # a speed above v_max lands in the last bin; a coarser bin width changes the bin count
    assert steering_support(np.array([[30.0, 0.1, 0, 0, 0]]))["delta0_max_rad"][-1] == 0.1  # type: ignore[index]
    assert len(steering_support(q, bin_m_s=2.0)["delta0_min_rad"]) == 14  # type: ignore[arg-type]


def test_within_steering_support_uses_the_neighbouring_bins_and_the_margin() -> None:
    q = np.zeros((2, 5))
    q[:, 0] = [5.2, 6.2]  # bins 10 and 12
    q[:, 1] = [0.1, 0.3]
    support = steering_support(q)
    v = np.full(7, 5.7)  # bin 11: empty itself, neighbours 10 and 12
    d = np.array([0.1, 0.3, 0.0901, 0.3099, 0.0899, 0.3101, 0.2])
    assert within_steering_support(v, d, support).tolist() == [True, True, True, True, False, False, True]
    # two bins away sees nothing; the edges of the speed range clip to the first and last bins
    assert within_steering_support(np.array([7.1, 4.1]), np.array([0.1, 0.1]), support).tolist() == [False, False]
    assert within_steering_support(np.array([6.9]), np.array([0.3]), support).tolist() == [True]
    v, d = np.array([5.7, 4.7, 4.7, 4.7]), np.array([0.2, 0.2, 0.1, 0.095])
    assert within_steering_support(v, d, support, margin_rad=0.0).tolist() == [True, False, True, False]
    edge = steering_support(np.array([[0.1, 0.05, 0, 0, 0], [27.9, -0.05, 0, 0, 0]]))
    got = within_steering_support(np.array([-1.0, 0.0, 40.0, 28.0]), np.array([0.05, 0.05, -0.05, 0.2]), edge)
    assert got.tolist() == [True, True, True, False]


def test_validate_queries_accepts_one_or_many() -> None:
    one = validate_queries([1, 0, 2, 3, 0], vehicle=PAPER)
    assert one.shape == (1, 5) and one.dtype == np.float64
    many = validate_queries(np.zeros((3, 5), dtype=np.float32), vehicle=PAPER)
    assert many.shape == (3, 5) and many.dtype == np.float64
    assert validate_queries([[28.0, -1.0, 0, 0, 0], [0.0, 1.0, 0, 0, 0]], vehicle=PAPER).shape == (2, 5)


@pytest.mark.parametrize(
    ("queries", "message"),
    [
        ([], "no queries: the batch is empty"),
        ([[1, 2, 3]], r"shape \[N, 5\] \(v0, delta0, xf, yf, thetaf\), got \[1, 3\]"),
        ([1, 2, 3, 4], r"got \[4\]"),
        ([[[1, 2, 3, 4, 5]]], r"got \[1, 1, 5\]"),
        ([["a", 0, 0, 0, 0]], "must be numbers"),
        ([[1, 0, 0, 0, 0], [1, 0, float("nan"), 0, 0]], "query 1: xf is nan .must be finite."),
        ([[1, 0, 0, 0, 0], [1, 0, 0, 0, float("inf")]], "query 1: thetaf is inf"),
        ([[1, 0, 0, 0, 0], [-0.5, 0, 0, 0, 0]], "query 1: v0 = -0.5 m/s is negative"),
        ([[1, 0, 0, 0, 0], [28.5, 0, 0, 0, 0]], "query 1: v0 = 28.5 m/s exceeds v_max = 28.0 m/s"),
        ([[1, 0, 0, 0, 0], [1, -1.5, 0, 0, 0]], r"query 1: \|delta0\| = 1.5 rad exceeds the steering limit 1.0 rad"),
    ],
)
def test_validate_queries_names_the_problem(queries: object, message: str) -> None:
    with pytest.raises(InvalidQueryError, match=message):
        validate_queries(queries, vehicle=PAPER)


def test_validate_queries_takes_the_vehicle_limits() -> None:
    slow = dataclasses.replace(PAPER, v_max_m_s=10.0, delta_max_rad=0.5)
    with pytest.raises(InvalidQueryError, match=r"exceeds v_max = 10\.0"):
        validate_queries([11.0, 0, 0, 0, 0], slow)
    with pytest.raises(InvalidQueryError, match=r"steering limit 0\.5"):
        validate_queries([1.0, 0.6, 0, 0, 0], slow)


def test_the_slack_edges_are_inside() -> None:
    assert initial_state_admissible(0.0, 1.0 * (1.0 + 1e-9), vehicle=PAPER)
    assert not initial_state_admissible(
        10.0, 0.3, dataclasses.replace(PAPER, wheelbase_m=1.3)
    )  # the vehicle's wheelbase counts
    assert initial_state_admissible(10.0, 0.3, dataclasses.replace(PAPER, wheelbase_m=10.0))


def test_steering_support_at_the_ends_of_the_speed_range() -> None:
    # data only in bin 2 (1.0..1.5 m/s): a standstill query (bin 0) sees bins 0 and 1 only
    low = steering_support(np.array([[1.2, 0.0, 0, 0, 0]]))
    assert within_steering_support(np.array([0.0, 0.6]), np.array([0.0, 0.0]), low).tolist() == [False, True]
    # data only in bin 53: the top speed (bin 55) sees bins 54 and 55 only
    high = steering_support(np.array([[26.7, 0.0, 0, 0, 0]]))
    assert within_steering_support(np.array([27.9, 27.2]), np.array([0.0, 0.0]), high).tolist() == [False, True]
    # at the first and last bins the range is the data's, not unbounded
    ends = steering_support(np.array([[0.1, 0.0, 0, 0, 0], [0.2, 0.05, 0, 0, 0], [27.9, 0.0, 0, 0, 0]]))
    got = within_steering_support(np.array([0.0, 0.0, 27.9, 27.9]), np.array([0.05, 0.5, 0.0, 0.5]), ends)
    assert got.tolist() == [True, False, True, False]


def test_the_empty_batch_message_is_exact() -> None:
    with pytest.raises(InvalidQueryError, match=r"^no queries: the batch is empty$"):
        validate_queries(np.zeros((0, 5)), vehicle=PAPER)


@pytest.mark.parametrize("fields", [QUERY_FIELDS, QUERY_FIELDS_A0])
def test_validate_queries_at_the_bounds_passes_and_one_ulp_past_fails(fields: tuple[str, ...]) -> None:
    # The one-comparison fast path of validate_queries must let exactly what its detailed checks let pass.
    edge = [PAPER.v_max_m_s, -PAPER.delta_max_rad] + ([PAPER.a_min_m_s2] if "a0" in fields else []) + [1e308, -1e308, 0]
    assert validate_queries([edge], PAPER, fields).tolist() == [edge]
    assert validate_queries([[0.0, PAPER.delta_max_rad, *edge[2:]]], PAPER, fields)[0, 0] == 0.0
    last = len(fields) - 1
    past = [(0, np.nextafter(PAPER.v_max_m_s, 99)), (0, -1e-300), (1, np.nextafter(-1.0, -9)), (last, float("inf")),
            (last - 1, float("-inf")), (2, float("nan"))]  # fmt: skip
    for column, value in past:
        bad = list(edge)
        bad[column] = value
        with pytest.raises(InvalidQueryError, match="query 0"):
            validate_queries([bad], PAPER, fields)
    assert validate_queries([[1e300, 5.0, *edge[2:]]], None, fields)[0, 0] == 1e300  # no vehicle: v0 >= 0, finite
