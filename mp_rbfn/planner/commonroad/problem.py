"""A CommonRoad planning problem (the worker's ``load`` answer) as the sampling planner's ``Scenario``.

Frames: CommonRoad gives the centres of the vehicles' rectangles; for the ego (KS model) that is its centre of
gravity, and the model's frame (the served trajectories) is its rear axle, ``b`` behind it along the heading.
The planner works in rear-axle poses with the ego's rectangle ``b`` ahead of the axle; the other vehicles'
poses stay centres (their footprints have ``rear_axle_to_centre_m = 0``). Times: ``t`` [s] from the planning
problem's initial time step, ``step = initial_step + round(t / dt)``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.planner.geometry import Footprint, Polyline, wrap_angle
from mp_rbfn.planner.scenarios import EgoState, GridRanges, Obstacle, Scenario

FAR_AWAY_M = 1.0e6  # where a vehicle is before it appears and after its trajectory ends
ROAD_MARGIN_M = 0.1  # the planner's road band stays this far inside the lanelets' union (tracking error) [m]
GOAL_SPEED_MARGIN_M_S = 1.0  # cruise this far below the top of the goal's speed interval (at most a quarter of it)
CLEARANCE_M = 0.25  # the planner sees the other vehicles this much larger on every side [m]
N_DISCS = 5  # discs per vehicle in the planner's collision check: tighter than the demo's 3 where vehicles cross


@dataclass(frozen=True)
class TrajectoryObstacle(Obstacle):
    """Another vehicle along the trajectory the scenario gives it: ``track`` [K, 5] rows (t [s], x, y, theta, v),
    rectangle centres; linear between samples, absent (far away) outside them. ``x, y, theta, v`` are its
    first sample (what ``Obstacle`` holds)."""

    track: np.ndarray = field(default_factory=lambda: np.zeros((1, 5)))
    rectangle: Footprint | None = None  # its true rectangle (``footprint`` is what the planner checks against)

    def predict(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        tr = self.track
        if len(tr) == 1:  # a static obstacle, or one given by its initial state only: it stays there
            return np.broadcast_to(tr[0, 1:4], (*t.shape, 3)).copy()
        theta = np.unwrap(tr[:, 3])
        pose = np.stack([np.interp(t, tr[:, 0], tr[:, 1]), np.interp(t, tr[:, 0], tr[:, 2]),
                         np.interp(t, tr[:, 0], theta)], axis=-1)  # fmt: skip
        pose[(t < tr[0, 0] - 1e-9) | (t > tr[-1, 0] + 1e-9)] = (FAR_AWAY_M, FAR_AWAY_M, 0.0)
        return pose

    def speed(self, t: np.ndarray) -> np.ndarray:
        """Speed [m/s] at times ``t`` (NaN where absent)."""
        t = np.asarray(t, dtype=np.float64)
        v = np.interp(t, self.track[:, 0], self.track[:, 4])
        return np.where((t < self.track[0, 0] - 1e-9) | (t > self.track[-1, 0] + 1e-9), np.nan, v)


def rectangle_of(ob: Obstacle) -> Footprint:
    """Another vehicle's true rectangle (the planner checks against one CLEARANCE_M larger)."""
    rect = getattr(ob, "rectangle", None)
    return rect if isinstance(rect, Footprint) else ob.footprint


@dataclass(frozen=True)
class Goal:
    """The goal region: its time window [s from the start], speed and heading intervals (None: any), its
    polygons, and where it lies along the reference path (``s_range`` [m])."""

    t_range: tuple[float, float]
    velocity: tuple[float, float] | None
    orientation: tuple[float, float] | None
    polygons: tuple[np.ndarray, ...]
    s_range: tuple[float, float]

    @property
    def s_target(self) -> float:
        """Where to arrive [m along the path]: the middle of the region, which leaves the most slack for being
        early or late (the speed target is capped by the cruise speed, so a long region only means "go on")."""
        lo, hi = self.s_range
        return 0.5 * (lo + hi)

    @property
    def t_target(self) -> float:
        """When to arrive [s]: a quarter into the time window."""
        lo, hi = self.t_range
        return lo + 0.25 * (hi - lo)


@dataclass(frozen=True)
class VehicleParameters:
    """The ego's CommonRoad vehicle (type 2, BMW 320i, unless the model's profile is another): rectangle, axle
    distances from the centre of gravity,
    and the bounds that CommonRoad's KS model and feasibility checker apply."""

    length_m: float
    width_m: float
    a_m: float  # centre of gravity to front axle
    b_m: float  # centre of gravity to rear axle
    steering_max_rad: float
    steering_rate_max_rad_s: float
    a_max_m_s2: float
    v_switch_m_s: float
    v_max_m_s: float

    @property
    def wheelbase_m(self) -> float:
        return self.a_m + self.b_m


@dataclass(frozen=True)
class DriveProblem:
    """Everything ``drive`` needs of one CommonRoad planning problem."""

    scenario_id: str
    planning_problem_id: int
    dt: float  # the scenario's time step [s]
    initial_step: int
    start: EgoState  # rear axle
    vehicle: VehicleParameters
    scenario: Scenario  # the planner's view: reference path, band, obstacles, footprints
    goal: Goal
    speed_limit_m_s: float | None
    route: tuple[int, ...]
    lanelets: tuple[tuple[np.ndarray, np.ndarray], ...]  # (left bound [P, 2], right bound [P, 2]) for drawing
    data: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def t_end(self) -> float:
        """The end of the goal's time window [s]."""
        return self.goal.t_range[1]

    def rear_axle(self, x: float, y: float, theta: float) -> tuple[float, float]:
        """The rear axle of a CommonRoad (centre of gravity) position."""
        b = self.vehicle.b_m
        return x - b * np.cos(theta), y - b * np.sin(theta)

    def centre(self, x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre of gravity (CommonRoad's position) of rear-axle positions."""
        b = self.vehicle.b_m
        return np.asarray(x) + b * np.cos(theta), np.asarray(y) + b * np.sin(theta)

    def cruise_speed(self) -> float:
        """The speed to drive at when not timing the arrival [m/s]: the speed limit, else the initial speed,
        inside the goal's speed interval (GOAL_SPEED_MARGIN_M_S below its top) and the model's range."""
        v = self.speed_limit_m_s if self.speed_limit_m_s is not None else max(self.start.v, 1.0)
        if self.goal.velocity is not None:  # below its upper end by a margin (the planner overshoots a little)
            lo, hi = self.goal.velocity
            v = min(v, max(hi - min(GOAL_SPEED_MARGIN_M_S, 0.25 * (hi - lo)), 0.0))
        return float(np.clip(v, 0.0, self.scenario.vehicle.v_max_m_s))

    def desired_speed(self, t: float, s: float) -> float:
        """The planner's speed target at time ``t`` [s] and arc length ``s`` [m]: the cruise speed, or slower so
        as to reach ``goal.s_target`` no earlier than ``goal.t_target``."""
        cruise = self.cruise_speed()
        left = self.goal.t_target - t
        if left <= 0.0:
            return cruise
        return float(np.clip((self.goal.s_target - s) / left, 0.0, cruise))


def grid_ranges_for(scenario: Scenario, state: EgoState, base: GridRanges) -> GridRanges:
    """``base`` widened so that the reference path's point at the middle of the xf range (its lateral offset and
    heading relative to the ego) lies well inside the yf and thetaf ranges (a curve, a junction)."""
    xf = base.xf(state.v, scenario.vehicle)
    s_now = float(scenario.reference.project(np.array([state.x, state.y])).s)
    px, py, heading = scenario.reference.point_at(s_now + 0.5 * (xf[0] + xf[1]))
    c, s = np.cos(state.theta), np.sin(state.theta)
    y_rel = abs(-s * (px - state.x) + c * (py - state.y))
    th_rel = abs(float(wrap_angle(heading - state.theta)))
    y_half = max(base.yf[1], np.ceil(y_rel + 4.0))
    th_step = base.thetaf[2]
    th_half = max(base.thetaf[1], th_step * np.ceil((th_rel + 3 * th_step) / th_step))
    return replace(base, yf=(-y_half, y_half, base.yf[2]), thetaf=(-th_half, th_half, th_step))


def local_reference(reference: Polyline, s_now: float, v: float, behind_m: float = 15.0) -> Polyline:
    """The part of ``reference`` from ``behind_m`` behind arc length ``s_now`` to past what a 3 s candidate at
    speed ``v`` [m/s] reaches (3.5 v + 40 m): the planner projects every candidate onto every segment."""
    lo, hi = s_now - behind_m, s_now + 3.5 * v + 40.0
    i = max(int(np.searchsorted(reference.s, lo)) - 1, 0)
    j = min(int(np.searchsorted(reference.s, hi)) + 1, len(reference.s))
    return Polyline(reference.vertices[i:j]) if j - i >= 2 else reference


def from_worker(data: dict[str, Any], model_vehicle: VehicleProfile = PAPER) -> DriveProblem:
    """Build the DriveProblem of a worker ``load`` answer for a model of ``model_vehicle`` (the planner's limits;
    the ego's rectangle and KS bounds are the worker's CommonRoad vehicle)."""
    dt = float(data["dt"])
    init = data["initial"]
    step0 = int(init["step"])
    vehicle = VehicleParameters(**{k: float(v) for k, v in data["vehicle"].items()})
    reference = Polyline(np.asarray(data["reference"], dtype=np.float64))
    b = vehicle.b_m
    theta0 = float(init["theta"])
    v0 = float(init["v"])
    delta0 = float(np.arctan(init["yaw_rate"] * vehicle.wheelbase_m / v0)) if v0 > 0.1 else 0.0
    start = EgoState(init["x"] - b * np.cos(theta0), init["y"] - b * np.sin(theta0), theta0, v0, delta0)
    obstacles = []
    for ob in data["obstacles"]:
        rows = np.asarray(ob["states"], dtype=np.float64)
        track = np.column_stack([(rows[:, 0] - step0) * dt, rows[:, 1:]])
        first = track[0]
        fp = Footprint(float(ob["length"]) + 2 * CLEARANCE_M, float(ob["width"]) + 2 * CLEARANCE_M,
                       rear_axle_to_centre_m=0.0, n_discs=N_DISCS)  # fmt: skip
        true = Footprint(float(ob["length"]), float(ob["width"]), rear_axle_to_centre_m=0.0)
        obstacles.append(TrajectoryObstacle(first[1], first[2], first[3], first[4], fp, track=track, rectangle=true))
    g = data["goal"]
    polygons = tuple(np.asarray(p, dtype=np.float64) for p in g["polygons"])
    steps = g["time_steps"] or [step0, step0 + 1000]
    t_range = ((steps[0] - step0) * dt, (steps[1] - step0) * dt)
    s_range = _goal_s_range(reference, polygons, start)
    goal = Goal(
        t_range=(float(t_range[0]), float(t_range[1])),
        velocity=(float(g["velocity"][0]), float(g["velocity"][1])) if g["velocity"] else None,
        orientation=(float(g["orientation"][0]), float(g["orientation"][1])) if g["orientation"] else None,
        polygons=polygons,
        s_range=s_range,
    )
    lo, hi = (float(x) for x in data["band"])
    lo, hi = min(lo + ROAD_MARGIN_M, 0.0), max(hi - ROAD_MARGIN_M, 0.0)
    ego_fp = Footprint(vehicle.length_m, vehicle.width_m, rear_axle_to_centre_m=b, n_discs=N_DISCS)
    scenario = Scenario(
        name=str(data["scenario_id"]), reference=reference, road=(lo, hi), desired_speed_m_s=v0, start=start,
        obstacles=tuple(obstacles), ranges=GridRanges(), ego_footprint=ego_fp, vehicle=model_vehicle,
    )  # fmt: skip
    lanelets = tuple((np.asarray(lan["left"]), np.asarray(lan["right"])) for lan in data["lanelets"])
    return DriveProblem(
        scenario_id=str(data["scenario_id"]), planning_problem_id=int(data["planning_problem_id"]), dt=dt,
        initial_step=step0, start=start, vehicle=vehicle, scenario=scenario, goal=goal,
        speed_limit_m_s=None if data["speed_limit_m_s"] is None else float(data["speed_limit_m_s"]),
        route=tuple(int(i) for i in data["route"]), lanelets=lanelets, data=data,
    )  # fmt: skip


def _goal_s_range(reference: Polyline, polygons: tuple[np.ndarray, ...], start: EgoState) -> tuple[float, float]:
    """The arc-length interval [m] of the goal polygons' points near the reference path (within 4 m), ahead of
    the start; with no polygon (a goal in time only) the whole path ahead."""
    s0 = float(reference.project(np.array([start.x, start.y])).s)
    if not polygons:
        return s0, reference.length
    pts = np.vstack([_densify(p) for p in polygons])
    proj = reference.project(pts)
    near = (np.abs(proj.d) < 4.0) & (proj.s > s0)
    s = proj.s[near] if near.any() else proj.s
    return float(s.min()), float(s.max())


def _densify(poly: np.ndarray, step: float = 1.0) -> np.ndarray:
    """A polygon's boundary [P, 2] with points at most ``step`` [m] apart."""
    out = [poly[:1]]
    for a, b in itertools.pairwise(poly):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
    return np.vstack(out)
