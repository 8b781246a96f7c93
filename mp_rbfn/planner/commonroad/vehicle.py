"""The ego as CommonRoad's kinematic single-track (KS) model drives it: each step it tracks the planned
trajectory with constant inputs (steering rate, acceleration) kept within the bounds that CommonRoad's KS model
and feasibility checker apply, and integrates the KS equations. The driven trajectory is thus one that
``commonroad_dc``'s feasibility checker reconstructs inputs for.

Tracking (``track``): the acceleration takes the speed to the plan's at t = dt; the steering rate is the one
(of a fan within the bounds) whose steering offset from the plan, held for ``LOOKAHEAD_S``, keeps the car
closest to the plan's path (lateral and heading error at each step). So the driven path stays on the plan
that passed the planner's checks even where the plan's heading does not quite follow its own steering (model
error) or the state lags the plan (the steering rate bound).

State ``[x, y, delta, v, theta]`` of the rear axle (m, m, rad, m/s, rad), as in CommonRoad's KS dynamics.
"""

from __future__ import annotations

import math

import numpy as np

from mp_rbfn.planner.commonroad.problem import VehicleParameters

INPUT_MARGIN = 0.995  # keep inputs this fraction inside the bounds (the checker rounds reconstructed inputs)
SUBSTEPS = 20  # RK4 steps per time step
LOOKAHEAD_S = 0.5  # how far ahead the tracker compares the car with the plan [s]
N_RATES = 21  # steering rates tried by the tracker
STEERING_WEIGHT = 1.0  # [m^2 / rad^2]: a steering angle departing from the plan's costs like this
HEADING_WEIGHT_M = 2.0  # heading error [rad] counts like a lateral error [m] of this many metres per rad


def _constrained(delta: float, v: float, rate: float, acc: float, p: VehicleParameters) -> tuple[float, float]:
    """CommonRoad's steering and acceleration constraints (vehiclemodels' KS model applies them inside)."""
    rate = min(max(rate, -p.steering_rate_max_rad_s), p.steering_rate_max_rad_s)
    if (delta <= -p.steering_max_rad and rate <= 0) or (delta >= p.steering_max_rad and rate >= 0):
        rate = 0.0
    upper = p.a_max_m_s2 * p.v_switch_m_s / v if v > p.v_switch_m_s else p.a_max_m_s2
    acc = min(max(acc, -p.a_max_m_s2), upper)
    if v >= p.v_max_m_s and acc >= 0:
        acc = 0.0
    return rate, acc


State = tuple[float, float, float, float, float]


def _derivative(x: State, u: tuple[float, float], p: VehicleParameters) -> State:
    rate, acc = _constrained(x[2], x[3], u[0], u[1], p)
    v, theta = x[3], x[4]
    return v * math.cos(theta), v * math.sin(theta), rate, acc, v / p.wheelbase_m * math.tan(x[2])


def simulate(x: np.ndarray, u: np.ndarray, dt: float, p: VehicleParameters) -> np.ndarray:
    """The KS state after ``dt`` [s] from ``x`` under constant input ``u`` = (steering rate, acceleration).

    RK4 in ``SUBSTEPS`` steps on Python floats: a step's 80 derivatives took ~1 ms so against ~5 ms on numpy
    5-vectors (numpy's cost per call dominates arrays this small), with the same values bit for bit."""
    h = dt / SUBSTEPS
    s: State = tuple(float(v) for v in x)  # type: ignore[assignment]
    inputs = (float(u[0]), float(u[1]))
    for _ in range(SUBSTEPS):
        k1 = _derivative(s, inputs, p)
        k2 = _derivative(_axpy(s, 0.5 * h, k1), inputs, p)
        k3 = _derivative(_axpy(s, 0.5 * h, k2), inputs, p)
        k4 = _derivative(_axpy(s, h, k3), inputs, p)
        s = tuple(
            a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4, strict=True)
        )  # type: ignore[assignment]
    return np.array(s)


def _axpy(x: State, a: float, k: State) -> State:
    """x + a k, element by element."""
    return tuple(xi + a * ki for xi, ki in zip(x, k, strict=True))  # type: ignore[return-value]


def tracking_input(x: np.ndarray, target_delta: float, target_v: float, dt: float, p: VehicleParameters) -> np.ndarray:
    """The constant input that takes steering angle and speed from ``x`` to the targets in ``dt``, within the
    bounds (steering rate, acceleration, and the friction circle a^2 + (v theta')^2 <= a_max^2)."""
    delta, v = float(x[2]), float(x[3])
    rate_max = INPUT_MARGIN * p.steering_rate_max_rad_s
    rate = float(np.clip((target_delta - delta) / dt, -rate_max, rate_max))
    # keep the steering angle itself inside its bound at the end of the step
    rate = float(np.clip(rate, (-p.steering_max_rad * INPUT_MARGIN - delta) / dt,
                         (p.steering_max_rad * INPUT_MARGIN - delta) / dt))  # fmt: skip
    upper = p.a_max_m_s2 * (p.v_switch_m_s / v if v > p.v_switch_m_s else 1.0)
    a_lat = v * v / p.wheelbase_m * abs(np.tan(delta))
    friction = float(np.sqrt(max(p.a_max_m_s2**2 - a_lat**2, 0.0)))
    hi = INPUT_MARGIN * min(upper, friction)
    lo = -INPUT_MARGIN * min(p.a_max_m_s2, friction)
    acc = float(np.clip((target_v - v) / dt, lo, hi))
    if v + acc * dt < 0.0:  # no reversing: stop at v = 0
        acc = -v / dt
    return np.array([rate, acc])


def _derivative_batch(x: np.ndarray, rate: np.ndarray, acc: np.ndarray, p: VehicleParameters) -> np.ndarray:
    """KS derivative of states x [n, 5] under (already constrained) inputs [n]."""
    return np.stack([x[:, 3] * np.cos(x[:, 4]), x[:, 3] * np.sin(x[:, 4]), rate, acc,
                     x[:, 3] / p.wheelbase_m * np.tan(x[:, 2])], axis=1)  # fmt: skip


def _rollout_step(x: np.ndarray, rate: np.ndarray, acc: np.ndarray, dt: float, p: VehicleParameters) -> np.ndarray:
    """One step of dt for a batch, RK4 in two substeps (enough to compare candidates)."""
    h = dt / 2
    for _ in range(2):
        k1 = _derivative_batch(x, rate, acc, p)
        k2 = _derivative_batch(x + 0.5 * h * k1, rate, acc, p)
        k3 = _derivative_batch(x + 0.5 * h * k2, rate, acc, p)
        k4 = _derivative_batch(x + h * k3, rate, acc, p)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def track(x: np.ndarray, plan: np.ndarray, plan_t: np.ndarray, dt: float, p: VehicleParameters) -> np.ndarray:
    """The input (steering rate, acceleration) for the next ``dt`` that follows ``plan`` [T, 5] (STATE_ORDER
    ``[x, y, v, delta, theta]`` at times ``plan_t`` [T] s from now, rear axle) from the KS state ``x``."""
    horizon = max(1, round(LOOKAHEAD_S / dt))
    t = dt * np.arange(1, horizon + 1)
    ref = np.stack([np.interp(t, plan_t, plan[:, i]) for i in range(5)], axis=1)  # [H, 5]
    base = tracking_input(x, float(ref[0, 3]), float(ref[0, 2]), dt, p)
    rate_max = INPUT_MARGIN * p.steering_rate_max_rad_s
    rates = np.unique(np.r_[np.linspace(-rate_max, rate_max, N_RATES), base[0]])
    lo = (-p.steering_max_rad * INPUT_MARGIN - x[2]) / dt
    hi = (p.steering_max_rad * INPUT_MARGIN - x[2]) / dt
    rates = np.unique(np.clip(rates, lo, hi))
    n = len(rates)
    xs = np.tile(np.asarray(x, dtype=np.float64), (n, 1))
    cost = np.zeros(n)
    offset = np.zeros(n)
    for h in range(horizon):
        if h == 0:
            rate, acc = rates, np.full(n, base[1])
        else:  # hold the steering offset from the plan, follow the plan's speed
            rate = np.clip((ref[h, 3] + offset - xs[:, 2]) / dt, -rate_max, rate_max)
            acc = np.clip((ref[h, 2] - xs[:, 3]) / dt, -INPUT_MARGIN * p.a_max_m_s2, INPUT_MARGIN * p.a_max_m_s2)
        xs = _rollout_step(xs, rate, acc, dt, p)
        if h == 0:
            offset = xs[:, 2] - ref[0, 3]
        ex, ey = xs[:, 0] - ref[h, 0], xs[:, 1] - ref[h, 1]
        lateral = -np.sin(ref[h, 4]) * ex + np.cos(ref[h, 4]) * ey
        heading = (xs[:, 4] - ref[h, 4] + np.pi) % (2 * np.pi) - np.pi
        cost += lateral**2 + (HEADING_WEIGHT_M * heading) ** 2
    # ties (at a standstill the steering moves nothing) go to the plan's own steering rate
    cost += STEERING_WEIGHT * ((rates - base[0]) * dt) ** 2
    return np.array([float(rates[int(np.argmin(cost))]), float(base[1])])
