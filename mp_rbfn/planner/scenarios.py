"""The demo scenarios: the paper's overtaking example (Fig. 5) and a 90 degree left turn at a T-junction.

A scenario fixes the road (a reference path and the lateral band around it that is drivable), the
desired speed, the other vehicles (constant-velocity predictions), the ego's start state, the grid
ranges the planner requests around the current speed, and what counts as a completed maneuver.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mp_rbfn.kernel.contract import r_max
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.planner.geometry import Footprint, Polyline, left_turn_path, straight_path, wrap_angle

LANE_WIDTH_M = 3.5


@dataclass(frozen=True)
class EgoState:
    """The ego's rear-axle pose and the states the model's query takes: speed, steering angle and (the a0 variant's)
    longitudinal acceleration, which the planner carries from one plan to the next."""

    x: float
    y: float
    theta: float
    v: float
    delta: float
    a: float = 0.0  # m/s^2: the acceleration the car has now (a0 of an a0-variant model's query)

    def as_array(self) -> np.ndarray:  # STATE_ORDER: [x, y, v, delta, theta]
        return np.array([self.x, self.y, self.v, self.delta, self.theta])


@dataclass(frozen=True)
class Obstacle:
    """Another vehicle (rear-axle pose at t = 0) driving straight at a constant speed."""

    x: float
    y: float
    theta: float
    v: float
    footprint: Footprint = field(default_factory=Footprint)

    def predict(self, t: np.ndarray) -> np.ndarray:
        """Poses [..., 3] (x, y, theta) at times ``t`` [...] (constant velocity)."""
        t = np.asarray(t, dtype=np.float64)
        x = self.x + self.v * np.cos(self.theta) * t
        y = self.y + self.v * np.sin(self.theta) * t
        return np.stack([x, y, np.full_like(t, self.theta)], axis=-1)


@dataclass(frozen=True)
class GridRanges:
    """The grid requested at each step around the current speed v0 (vehicle frame):
    xf from max(0, xf_ahead_s v0 - xf_back_m) to xf_ahead_s v0 + xf_forward_m (capped by r_max(v0)), step xf_step;
    yf and thetaf (min, max, step), shifted by less than a half step onto the reference path if ``align``, or,
    with ``centred``, offsets from the reference path's lateral position and heading at the middle of the xf
    range (a fan around the path instead of around the vehicle's heading: far fewer candidates in turns)."""

    xf_ahead_s: float = 3.0
    xf_back_m: float = 24.0
    xf_forward_m: float = 12.0
    xf_step: float = 3.0
    yf: tuple[float, float, float] = (-8.0, 8.0, 1.0)
    thetaf: tuple[float, float, float] = (-0.8, 0.8, 0.16)
    align: bool = True  # shift the yf / thetaf lattices onto the reference path (Planner.ranges)
    centred: bool = False  # yf / thetaf are offsets from the reference path (Planner.ranges)

    def xf(self, v0: float, vehicle: VehicleProfile = PAPER) -> tuple[float, float, float]:
        hi = min(self.xf_ahead_s * v0 + self.xf_forward_m, float(r_max(v0, vehicle)))
        lo = min(max(0.0, self.xf_ahead_s * v0 - self.xf_back_m), hi)
        return (lo, hi, self.xf_step)


@dataclass(frozen=True)
class Scenario:
    name: str
    reference: Polyline  # the path the ego should follow
    road: tuple[float, float]  # drivable lateral offsets from the reference [m] (right edge, left edge)
    desired_speed_m_s: float
    start: EgoState
    obstacles: tuple[Obstacle, ...] = ()
    ranges: GridRanges = field(default_factory=GridRanges)
    curve_a_lat_m_s2: float = 3.5  # the reference speed in curves: sqrt(a / curvature), at most the desired speed
    ego_footprint: Footprint = field(default_factory=Footprint)
    lane_centres: tuple[float, ...] = (0.0,)  # lateral offsets of lane centres (drawing)
    view: tuple[float, float, float, float] | None = None  # x_min, x_max, y_min, y_max for figures
    # The vehicle profile of the model the planner calls (its service metadata): the kinematic safety net, the
    # grid's reach and the state clamp use it; ``ego_footprint`` is its rectangle where the driver sets it so.
    vehicle: VehicleProfile = PAPER

    def completed(self, ego: np.ndarray, obstacles: np.ndarray, collided: bool) -> tuple[bool, str]:
        """Was the maneuver completed at the final state? ``ego`` [K+1, 5] executed states (STATE_ORDER),
        ``obstacles`` [K+1, n_obs, 3] their poses. Returns (done, a reason in words)."""
        final = ego[-1]
        x, y, theta = float(final[0]), float(final[1]), float(final[4])
        proj = self.reference.project(np.array([x, y]))
        d = float(proj.d)
        if collided:
            return False, "collision"
        if self.name == "overtake":
            ahead = x - float(obstacles[-1, :, 0].max()) if obstacles.shape[1] else np.inf
            if ahead <= 10.0:
                return False, f"ego only {ahead:.1f} m ahead of the obstacle (need > 10 m)"
            if abs(d) > 0.5:
                return False, f"ego {d:+.2f} m from its lane centre (need within 0.5 m)"
            return True, f"{ahead:.1f} m ahead of the obstacle, {d:+.2f} m from the lane centre"
        past = float(proj.s) > self.curve_end_s
        heading_err = float(wrap_angle(theta - np.pi / 2))
        if not past:
            return False, f"not past the curve (s = {float(proj.s):.1f} m, curve ends at {self.curve_end_s:.1f} m)"
        if abs(heading_err) > 0.2:
            return False, f"heading {np.degrees(theta):.1f} deg (need within 0.2 rad of 90 deg)"
        if abs(d) > 1.0:
            return False, f"{d:+.2f} m from the path (need within 1 m)"
        return True, f"past the curve, heading {np.degrees(theta):.1f} deg, {d:+.2f} m from the path"

    @property
    def curve_end_s(self) -> float:
        """Arc length of the last vertex with curvature (0 for a straight path)."""
        curved = np.nonzero(self.reference.curvature > 1e-9)[0]
        return float(self.reference.s[curved[-1]]) if curved.size else 0.0


def overtake(length_m: float = 600.0) -> Scenario:
    """Paper Fig. 5: a straight two-lane road along x; the ego (20 m/s) in the right lane (y = 0) behind an
    obstacle 30 m ahead at a constant 10 m/s; the left lane is free."""
    half = LANE_WIDTH_M / 2
    return Scenario(
        name="overtake",
        reference=straight_path((-50.0, 0.0), (length_m, 0.0)),
        road=(-half, LANE_WIDTH_M + half),
        desired_speed_m_s=20.0,
        start=EgoState(0.0, 0.0, 0.0, 20.0, 0.0),
        obstacles=(Obstacle(30.0, 0.0, 0.0, 10.0),),
        ranges=GridRanges(),
        lane_centres=(0.0, LANE_WIDTH_M),
    )


def junction() -> Scenario:
    """A left turn at a T-junction: 30 m along x, a 90 degree left arc of radius 12 m, then along +y; the
    road is the band within 3 m of the path; desired speed 8 m/s (less in the curve)."""
    return Scenario(
        name="junction",
        reference=left_turn_path(approach_m=30.0, radius_m=12.0, exit_m=60.0),
        road=(-3.0, 3.0),
        desired_speed_m_s=8.0,
        start=EgoState(0.0, 0.0, 0.0, 8.0, 0.0),
        ranges=GridRanges(yf=(-6.0, 6.0, 1.0), thetaf=(-0.8, 0.8, 0.16), centred=True),
        view=(-5.0, 50.0, -6.0, 50.0),
    )


SCENARIOS = {"overtake": overtake, "junction": junction}

# The safety net's lateral limit: the vehicle's a_max_lat with this slack for model error (its steering limit as is).
A_LAT_SLACK = 1.05
