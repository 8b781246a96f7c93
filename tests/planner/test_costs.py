"""The planner's pieces with hand-checkable numbers: polyline projection, footprints, checks and costs."""

from __future__ import annotations

import numpy as np
import pytest

from mp_rbfn.kernel.contract import TIME_GRID
from mp_rbfn.planner.costs import CostWeights, evaluate, heading_residual, kinematics_ok
from mp_rbfn.planner.geometry import (
    Footprint,
    Polyline,
    disc_clearance,
    footprint_clearance,
    left_turn_path,
    rectangle_distance,
    straight_path,
)
from mp_rbfn.planner.planner import _aligned, clamp_state, remainder
from mp_rbfn.planner.scenarios import EgoState, Obstacle, Scenario

L_PATH = Polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))  # 10 m along +x, then 10 m along +y


def test_projection_onto_a_polyline() -> None:
    points = np.array([[5.0, 2.0], [5.0, -1.0], [12.0, 5.0], [11.0, -1.0], [-3.0, 4.0]])
    p = L_PATH.project(points)
    np.testing.assert_allclose(p.s, [5.0, 5.0, 15.0, 10.0, 0.0])
    # left of the travel direction is positive: (12, 5) is right of the +y leg; (-3, 4) is 5 m from the start
    np.testing.assert_allclose(p.d, [2.0, -1.0, -2.0, -np.sqrt(2.0), 5.0])
    np.testing.assert_allclose(p.heading, [0.0, 0.0, np.pi / 2, 0.0, 0.0])
    np.testing.assert_array_equal(p.segment, [0, 0, 1, 0, 0])


def test_projection_keeps_the_batch_shape() -> None:
    points = np.random.default_rng(0).uniform(-5, 15, size=(4, 31, 3, 2))
    p = L_PATH.project(points)
    assert p.s.shape == p.d.shape == p.heading.shape == (4, 31, 3)
    one = L_PATH.project(points[2, 7, 1])  # the same point on its own
    assert float(one.d) == pytest.approx(float(p.d[2, 7, 1]))


def test_left_turn_path_geometry_and_curve_speed() -> None:
    path = left_turn_path(approach_m=30.0, radius_m=12.0, exit_m=60.0, step_deg=5.0)
    chord = 2 * 12.0 * np.sin(np.radians(2.5))  # 18 chords of 5 degrees
    assert path.length == pytest.approx(30.0 + 18 * chord + 60.0)
    x, y, heading = path.point_at(path.length)
    assert (x, y, heading) == pytest.approx((42.0, 72.0, np.pi / 2))
    # on the straights the desired 8 m/s; in the arc sqrt(3.5 m/s^2 * 12 m) = 6.48 m/s
    v = path.speed_limit(np.array([10.0, 30.0 + 9 * chord]), v_max=8.0, a_lat_m_s2=3.5)
    np.testing.assert_allclose(v, [8.0, np.sqrt(3.5 * 12.0)], rtol=1e-3)
    assert straight_path((0.0, 0.0), (100.0, 0.0)).speed_limit(np.array([50.0]), 20.0, 3.5)[0] == 20.0


def test_approach_speed_brakes_in_time_for_a_turn_ahead() -> None:
    path = left_turn_path(approach_m=100.0, radius_m=12.0, exit_m=60.0, step_deg=5.0)
    in_arc = np.sqrt(3.5 * 12.0)  # 6.48 m/s
    far, near, inside = (path.approach_speed(s, 20.0, 3.5, 1.5, 60.0) for s in (0.0, 80.0, 110.0))
    assert far == 20.0  # the turn is beyond the look-ahead
    # 20 m before the arc: slow enough to brake at 1.5 m/s^2 to the arc's speed 10 m into it, not slower
    assert in_arc < near <= np.sqrt(in_arc**2 + 2 * 1.5 * 30.0)
    assert inside == pytest.approx(in_arc, rel=0.02)  # in the arc: its curve speed
    assert straight_path((0.0, 0.0), (100.0, 0.0)).approach_speed(10.0, 20.0, 3.5, 1.5, 60.0) == 20.0


def test_three_discs_cover_the_footprint() -> None:
    fp = Footprint()  # 4.5 m x 1.8 m, centre 1.3 m ahead of the rear axle
    np.testing.assert_allclose(fp.disc_offsets, [-0.2, 1.3, 2.8])
    assert fp.disc_radius == pytest.approx(np.hypot(0.75, 0.9))  # half the diagonal of a 1.5 m x 1.8 m piece
    corners = fp.corners(np.array(0.0), np.array(0.0), np.array(0.0))
    np.testing.assert_allclose(corners, [[-0.95, -0.9], [3.55, -0.9], [3.55, 0.9], [-0.95, 0.9]])
    discs = fp.discs(np.array(0.0), np.array(0.0), np.array(0.0))
    # every corner lies inside (on) a disc
    nearest = np.min(np.linalg.norm(corners[:, None] - discs[None], axis=-1), axis=1)
    assert np.all(nearest <= fp.disc_radius + 1e-12)


@pytest.mark.parametrize(
    ("other", "expected"),
    [
        ((0.0, 3.5, 0.0), 3.5 - 2 * np.hypot(0.75, 0.9)),  # side by side, lanes 3.5 m apart
        ((10.0, 0.0, 0.0), 10.0 - 0.2 - 2.8 - 2 * np.hypot(0.75, 0.9)),  # 10 m ahead: front disc to rear disc
        ((4.0, 0.0, 0.0), 4.0 - 0.2 - 2.8 - 2 * np.hypot(0.75, 0.9)),  # 4 m ahead: the discs overlap (< 0)
    ],
)
def test_disc_clearance(other: tuple[float, float, float], expected: float) -> None:
    fp = Footprint()
    a = fp.discs(np.array(0.0), np.array(0.0), np.array(0.0))
    b = fp.discs(*(np.array(v) for v in other))
    assert float(disc_clearance(a, b, fp.disc_radius, fp.disc_radius)) == pytest.approx(expected)


@pytest.mark.parametrize(
    ("other", "expected"),
    [
        ((10.0, 0.0, 0.0), 10.0 - 4.5),  # in line: bumper to bumper
        ((0.0, 3.5, 0.0), 3.5 - 1.8),  # side by side: side to side
        ((6.45, 0.0, np.pi / 2), 2.0),  # crossing ahead: front bumper 3.55, its side at 6.45 - 0.9
        ((2.0, 1.0, 0.3), 0.0),  # overlapping
    ],
)
def test_exact_rectangle_distance(other: tuple[float, float, float], expected: float) -> None:
    fp = Footprint()
    a = fp.corners(np.array(0.0), np.array(0.0), np.array(0.0))
    b = fp.corners(*(np.array(v) for v in other))
    assert float(rectangle_distance(a, b)) == pytest.approx(expected, abs=1e-9)


def _straight(y: float | np.ndarray, v: float = 20.0, delta: float = 0.0) -> np.ndarray:
    traj = np.zeros((len(TIME_GRID), 5))
    traj[:, 0], traj[:, 1], traj[:, 2], traj[:, 3] = v * TIME_GRID, y, v, delta
    return traj


def _road() -> Scenario:
    """A straight two-lane road (lanes at y = 0 and 3.5), a stopped car 20 m ahead in the ego's lane."""
    return Scenario(
        name="test", reference=straight_path((-50.0, 0.0), (500.0, 0.0)), road=(-1.75, 5.25),
        desired_speed_m_s=20.0, start=EgoState(0, 0, 0, 20, 0), obstacles=(Obstacle(20.0, 0.0, 0.0, 0.0),),
    )  # fmt: skip


def test_hard_checks_reject_collisions_leaving_the_road_and_kinematic_violations() -> None:
    candidates = np.stack([
        _straight(0.0),  # runs into the stopped car
        _straight(3.5),  # passes it in the left lane
        _straight(np.linspace(0.0, 8.0, len(TIME_GRID))),  # drifts off the left edge
        _straight(3.5, delta=0.1),  # 20^2 tan(0.1) / 2.6 = 15 m/s^2 (and a heading that ignores the steering)
    ])  # fmt: skip
    ev = evaluate(candidates, _road(), 0.0, CostWeights())
    np.testing.assert_array_equal(ev.rejected_by, [1, -1, 2, 0])  # collision, ok, road, kinematics
    assert np.isfinite(ev.total[1]) and np.all(np.isinf(ev.total[[0, 2, 3]]))
    # the passing car: discs 3.5 m apart sideways at the closest; lateral cost 0.3 * 3.5^2 (mean) + 0.3 * 3.5^2
    assert ev.clearance[1] == pytest.approx(3.5 - 2 * np.hypot(0.75, 0.9))
    assert ev.terms["lateral"][1] + ev.terms["lateral_end"][1] == pytest.approx(0.6 * 3.5**2)
    assert ev.terms["velocity"][1] == pytest.approx(0.0)
    assert 0 < ev.terms["proximity"][1] < 50.0 * np.exp(-ev.clearance[1] / 1.5) + 1e-12


def test_kinematic_limits_and_the_heading_residual() -> None:
    ok = _straight(0.0, v=20.0, delta=0.03)  # 20^2 tan(0.03) / 2.6 = 4.6 m/s^2 <= 4.9 * 1.05
    rate = 20.0 * np.tan(0.03) / 2.6
    ok[:, 4] = rate * TIME_GRID  # the heading turns as the steering says
    assert kinematics_ok(ok[None])[0]
    assert np.abs(heading_residual(ok[None])).max() < 1e-12
    fast = _straight(0.0, v=20.0, delta=0.04)  # 6.2 m/s^2
    fast[:, 4] = 20.0 * np.tan(0.04) / 2.6 * TIME_GRID
    skid = ok.copy()
    skid[:, 4] = 0.0  # steering without turning: 0.023 rad of residual per 0.1 s
    backwards = _straight(0.0, v=-1.0)
    assert not kinematics_ok(np.stack([fast, skid, backwards])).any()


def test_state_clamping_keeps_the_model_domain() -> None:
    state, clamped = clamp_state(EgoState(1.0, 2.0, 0.1, -0.5, 0.2))
    assert clamped and state.v == 0.0 and state.delta == 0.2  # v >= 0; at rest any steering up to 1 rad
    state, clamped = clamp_state(EgoState(1.0, 2.0, 0.1, 20.0, 0.05))
    assert clamped and state.delta == pytest.approx(np.arctan(4.9 * 2.6 / 400.0), rel=1e-3)  # g-g at t = 0
    assert clamp_state(EgoState(0, 0, 0, 20.0, 0.01)) == (EgoState(0, 0, 0, 20.0, 0.01), False)


def test_grid_alignment_and_plan_remainder() -> None:
    assert _aligned((-8.0, 8.0, 1.0), 0.3) == pytest.approx((-7.7, 8.3, 1.0))
    assert _aligned((-8.0, 8.0, 1.0), 0.7) == pytest.approx((-8.3, 7.7, 1.0))
    plan = _straight(1.0, v=10.0)
    rest = remainder(plan, 5)  # 5 steps executed: samples 5..30, then 5 more straight on at 10 m/s
    np.testing.assert_allclose(rest[:, 0], 10.0 * (TIME_GRID + 0.5))
    np.testing.assert_allclose(rest[:, 1], 1.0)
    np.testing.assert_allclose(remainder(plan, 40)[:, 0], 10.0 * (TIME_GRID + 4.0))


def _every_segment_at_once(path: Polyline, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nearest segment, squared distance and arc length of the foot point of points [M, 2], by one broadcast over
    every segment (the reference the per-segment pass of Polyline.project must equal, ties to the first segment)."""
    a, ab = path.vertices[:-1], np.diff(path.vertices, axis=0)
    length = np.diff(path.s)
    u = ab / length[:, None]
    rx, ry = points[:, None, 0] - a[None, :, 0], points[:, None, 1] - a[None, :, 1]
    t = np.minimum(np.maximum(rx * u[None, :, 0] + ry * u[None, :, 1], 0.0), length[None])
    ex, ey = rx - t * u[None, :, 0], ry - t * u[None, :, 1]
    dist2 = ex * ex + ey * ey
    best = np.argmin(dist2, axis=1)
    rows = np.arange(len(points))
    return best, dist2[rows, best], path.s[best] + t[rows, best]


def test_projection_is_the_nearest_of_every_segment_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    path = Polyline(np.cumsum(rng.uniform(-1.0, 3.0, size=(40, 2)), axis=0))  # a wiggly path of 39 segments
    points = rng.uniform(path.vertices.min(0) - 10, path.vertices.max(0) + 10, size=(5000, 2))
    points = np.vstack([points, path.vertices, 0.5 * (path.vertices[1:] + path.vertices[:-1])])  # on it, at vertices
    for line in (path, Polyline(path.vertices[:2])):  # 39 segments, and one (its own shortcut)
        p = line.project(points)
        segment, dist2, s = _every_segment_at_once(line, points)
        np.testing.assert_array_equal(p.segment, segment)
        np.testing.assert_array_equal(np.abs(p.d), np.sqrt(dist2))
        np.testing.assert_array_equal(p.s, s)
    with np.errstate(over="ignore", invalid="ignore"):
        odd = path.project(np.array([[np.nan, 0.0], [np.inf, 1.0], [1e300, -1e300]]))
    assert odd.segment.tolist() == [0, 0, 0] and odd.s.tolist() == [0.0, 0.0, 0.0]  # no segment is nearer than inf


def test_footprint_clearance_is_the_smallest_disc_pair_gap() -> None:
    rng = np.random.default_rng(4)
    ego = Footprint(4.5, 1.8, rear_axle_to_centre_m=1.4, n_discs=5)
    n, t = 200, 31
    x, y = rng.uniform(-20, 20, (n, t)), rng.uniform(-20, 20, (n, t))
    theta = rng.uniform(-np.pi, np.pi, (n, t))
    for other in (Footprint(5.0, 2.3, rear_axle_to_centre_m=0.0, n_discs=5), Footprint(), Footprint(n_discs=1)):
        pose = np.column_stack([rng.uniform(-10, 10, t), rng.uniform(-10, 10, t), rng.uniform(-4, 4, t)])
        pairs = disc_clearance(ego.discs(x, y, theta), other.discs(pose[:, 0], pose[:, 1], pose[:, 2])[None],
                               ego.disc_radius, other.disc_radius)  # fmt: skip
        fast = footprint_clearance(ego, x, y, theta, other, pose)
        assert fast.shape == (n, t)
        np.testing.assert_allclose(fast, pairs, atol=1e-9)
        assert ((fast <= 0) == (pairs <= 0)).all()  # the same collisions


def test_road_is_checked_before_collisions_and_the_last_resort_still_sees_every_clearance() -> None:
    sc = _road()
    hit_then_off = _straight(0.0, v=10.0)  # runs into the stopped car 20 m ahead ...
    hit_then_off[-3:, 1] = 8.0  # ... and ends off the road
    drifting_left = _straight(np.linspace(3.5, 12.0, len(TIME_GRID)))  # clear of the car, off the left edge
    ev = evaluate(np.stack([hit_then_off, _straight(3.5)]), sc, 0.0, CostWeights())
    np.testing.assert_array_equal(ev.rejected_by, [2, -1])  # the road's rejection: its check comes first
    assert np.isinf(ev.clearance[0]) and np.isfinite(ev.clearance[1])  # collisions only checked on the road
    # nothing passes: the planner's last resort (the largest clearance) needs them all, so all are computed
    ev = evaluate(np.stack([hit_then_off, drifting_left]), sc, 0.0, CostWeights())
    assert not ev.feasible.any() and np.isinf(ev.relaxed).all()
    assert np.isfinite(ev.clearance).all() and ev.clearance[0] <= 0 < ev.clearance[1]
