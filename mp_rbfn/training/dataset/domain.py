"""The sampling grid (paper Section III-A) and sound necessary conditions that skip unreachable points.

Every screen here is a *relaxation* of the OCP: it drops coupling between constraints, so a point it
rejects violates a constraint of every trajectory, and the OCP could not solve it either. Where the
OCP's discretisation (constraints at nodes only, Heun steps) could admit slightly more than the
continuous bound, a margin is added; ``tests/training/test_domain.py`` checks on a sample that no
point the OCP solves is ever skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mp_rbfn.kernel.contract import (
    HORIZON_S,
    SamplingGrid,
    initial_gg_use,
    initial_state_admissible,
    r_max,
    r_min,
)
from mp_rbfn.kernel.vehicle import VehicleProfile

HEADING_MARGIN_REL = 0.15  # relative slack on the heading-change bound (node-only constraints)
HEADING_MARGIN_ABS_RAD = 0.05
# a0 variant: slack on the g-g ellipse at t = 0 (the query fixes it exactly; float32 queries round a0) and on the
# a0-dependent reach (node-only g-g constraints between the nodes of the speed bound)
GG_START_SLACK = 1e-6
REACH_MARGIN_REL = 0.02
REACH_MARGIN_ABS_M = 0.5
_FINE_STEPS = 600  # time steps for integrating the heading bound over the 3 s horizon
# a0 of the a0 variant's tasks and off-grid draws: within this share of each side of what the g-g ellipse admits at
# t = 0 (``initial_acceleration_range``), room for float32 rounding of a query that must stay inside it
A0_RANGE_SHARE = 0.995


@dataclass(frozen=True)
class TaskGrid:
    """The candidate endpoints of one (v0, delta0) task, as an integer lattice.

    ``ix``, ``iy``, ``itheta`` index xf = ix * xf_step, yf = iy * yf_step, thetaf = thetaf_values[itheta].
    ``candidate`` [n_x, n_y, n_theta] marks the grid points inside the annulus (the domain);
    ``admissible`` the subset that passes the necessary conditions.
    """

    v0: float
    delta0: float
    ix: np.ndarray
    iy: np.ndarray
    thetaf: np.ndarray
    xf_step: float
    yf_step: float
    candidate: np.ndarray
    admissible: np.ndarray
    # [n_x, n_y, n_theta, 3] offsets (m, m, rad) added to each lattice point's (xf, yf, thetaf), or None:
    # the `continuous` preset jitters every end pose inside its cell, so the data leave the lattice.
    jitter: np.ndarray | None = None
    a0: float | None = None  # the a0 variant's initial acceleration [m/s^2] (None: the paper's, a(0) free)

    def query(self, i: int, j: int, k: int) -> np.ndarray:
        """The query [v0, delta0, xf, yf, thetaf] (a0 variant: [v0, delta0, a0, xf, yf, thetaf]) at (i, j, k)."""
        end = np.array([self.ix[i] * self.xf_step, self.iy[j] * self.yf_step, self.thetaf[k]])
        if self.jitter is not None:
            end += self.jitter[i, j, k]
        start = [self.v0, self.delta0] if self.a0 is None else [self.v0, self.delta0, self.a0]
        return np.concatenate([start, end])


def speed_envelope(
    v0: float, t: np.ndarray, vehicle: VehicleProfile, a0: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on v(t) [m/s]: full braking below, full power-limited acceleration above.

    Upper: dv/dt <= a_max min(1, v_s / v), capped at v_max (solved in closed form piecewise). With ``a0`` (the a0
    variant) the jerk bound holds a(t) within a0 +- j_max t too: ``_speed_envelope_a0``.
    """
    if a0 is not None:
        return _speed_envelope_a0(v0, a0, t, vehicle)
    lo = np.maximum(vehicle.v_min_m_s, v0 + vehicle.a_min_m_s2 * t)
    a_max, v_s = vehicle.a_max_long_m_s2, vehicle.v_switch_m_s
    # Below v_s: v = v0 + a_max t. Above: d(v^2)/dt = 2 a_max v_s, so v = sqrt(v1^2 + 2 a_max v_s (t - t1)).
    t_switch = max(0.0, (v_s - v0) / a_max)
    v_at_switch = max(v0, v_s)
    hi = np.where(
        t <= t_switch,
        v0 + a_max * t,
        np.sqrt(v_at_switch**2 + 2.0 * a_max * v_s * np.maximum(t - t_switch, 0.0)),
    )
    return lo, np.minimum(hi, vehicle.v_max_m_s)


def _speed_envelope_a0(v0: float, a0: float, t: np.ndarray, vehicle: VehicleProfile) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on v(t) [m/s] when a(0) = a0: a(t) is continuous with slope |j| <= j_max (Heun steps integrate the
    piecewise-constant jerk exactly), so a0 - j_max t <= a(t) <= a0 + j_max t, besides a_min <= a and the
    power-limited a <= a_max min(1, v_s / v). The upper bound's right-hand side is non-increasing in v, so
    integrating it (explicit Euler on ``t``, then a relative margin for the steps and the node-only g-g) bounds
    every v(t) from above; the lower one is exact in closed form (a piecewise-linear a, v >= 0)."""
    j = vehicle.j_long_max_m_s3
    a_lo = np.maximum(a0 - j * t, vehicle.a_min_m_s2)
    dt = np.diff(t)
    lo = v0 + np.concatenate([[0.0], np.cumsum(0.5 * (a_lo[1:] + a_lo[:-1]) * dt)])
    hi = np.empty_like(t)
    hi[0] = v = v0
    for k, step in enumerate(dt):
        powered = vehicle.a_max_long_m_s2 * min(1.0, vehicle.v_switch_m_s / max(v, 1e-9))
        v = min(v + step * min(a0 + j * t[k + 1], powered), vehicle.v_max_m_s)  # the later, larger ramp value
        hi[k + 1] = v
    hi = np.minimum(hi * (1.0 + REACH_MARGIN_REL) + 1e-6, vehicle.v_max_m_s)
    return np.maximum(lo * (1.0 - REACH_MARGIN_REL) - 1e-6, vehicle.v_min_m_s), hi


def reach_a0(v0: float, a0: float, vehicle: VehicleProfile) -> float:
    """The a0 variant's outer radius [m]: |p(T)| is at most the path length, at most the integral of the upper speed
    bound with a(0) = a0 (``_speed_envelope_a0``), plus REACH_MARGIN_ABS_M."""
    t = np.linspace(0.0, HORIZON_S, _FINE_STEPS + 1)
    _, hi = _speed_envelope_a0(v0, a0, t, vehicle)
    return float(np.trapezoid(hi, t)) + REACH_MARGIN_ABS_M


def steering_envelope(delta0: float, t: np.ndarray, vehicle: VehicleProfile) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on delta(t) [rad]: rate-limited from delta0, and able to return to 0 at T (delta(T) = 0)."""
    rate, d_max = vehicle.v_delta_max_rad_s, vehicle.delta_max_rad
    back = rate * (HORIZON_S - t)
    hi = np.minimum.reduce([np.full_like(t, d_max), delta0 + rate * t, back])
    lo = np.maximum.reduce([np.full_like(t, -d_max), delta0 - rate * t, -back])
    return lo, hi


def _max_yaw_rate(delta_hi: np.ndarray, v_lo: np.ndarray, v_hi: np.ndarray, vehicle: VehicleProfile) -> np.ndarray:
    """Upper bound of theta_dot = v tan(delta) / l over delta <= delta_hi, v in [v_lo, v_hi], with the
    lateral limit v^2 tan(delta) / l <= a_max_lat [rad/s]."""
    l_wb, a_lat = vehicle.wheelbase_m, vehicle.a_max_lat_m_s2
    tan_hi = np.tan(delta_hi)
    # delta_hi >= 0: min(v tan / l, a_lat / v) peaks at v* = sqrt(a_lat l / tan); clamp v* to the range.
    with np.errstate(divide="ignore", invalid="ignore"):
        v_star = np.sqrt(a_lat * l_wb / np.where(tan_hi > 0, tan_hi, np.inf))
    v_best = np.clip(v_star, v_lo, v_hi)
    positive = np.minimum(v_best * tan_hi / l_wb, a_lat / np.maximum(v_best, 1e-9))
    # delta_hi < 0: theta_dot <= v tan(delta_hi) / l < 0, least negative at the lowest speed.
    negative = v_lo * tan_hi / l_wb
    return np.where(tan_hi >= 0, positive, negative)


def _yaw_rate_bounds(
    v0: float, delta0: float, vehicle: VehicleProfile, a0: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """t [601] s, and the lower and upper bounds of the yaw rate theta_dot(t) [rad/s] on it."""
    t = np.linspace(0.0, HORIZON_S, _FINE_STEPS + 1)
    v_lo, v_hi = speed_envelope(v0, t, vehicle, a0)
    d_lo, d_hi = steering_envelope(delta0, t, vehicle)
    rate_hi = _max_yaw_rate(d_hi, v_lo, v_hi, vehicle)
    rate_lo = -_max_yaw_rate(-d_lo, v_lo, v_hi, vehicle)  # mirror: turning right is turning left of -delta
    return t, rate_lo, rate_hi


def _widened(lo: float, hi: float) -> tuple[float, float]:
    """[lo, hi] with the node-only margins added on both sides."""
    return lo - (HEADING_MARGIN_REL * abs(lo) + HEADING_MARGIN_ABS_RAD), hi + (
        HEADING_MARGIN_REL * abs(hi) + HEADING_MARGIN_ABS_RAD
    )


def _at_horizon(t: np.ndarray, rate_lo: np.ndarray, rate_hi: np.ndarray) -> tuple[float, float]:
    return float(np.trapezoid(rate_lo, t)), float(np.trapezoid(rate_hi, t))


def _running_extremes(t: np.ndarray, rate_lo: np.ndarray, rate_hi: np.ndarray) -> tuple[float, float]:
    """min over t of the integrated lower bound and max over t of the integrated upper bound [rad]."""
    dt = np.diff(t)
    cum_hi = np.concatenate([[0.0], np.cumsum(0.5 * (rate_hi[1:] + rate_hi[:-1]) * dt)])
    cum_lo = np.concatenate([[0.0], np.cumsum(0.5 * (rate_lo[1:] + rate_lo[:-1]) * dt)])
    return float(cum_lo.min()), float(cum_hi.max())


def heading_bounds(v0: float, delta0: float, vehicle: VehicleProfile, a0: float | None = None) -> tuple[float, float]:
    """Relaxed reachable interval of theta(T) [rad], margins included (``a0``: the a0 variant's speed bounds)."""
    return _widened(*_at_horizon(*_yaw_rate_bounds(v0, delta0, vehicle, a0)))


def heading_envelope(v0: float, delta0: float, vehicle: VehicleProfile, a0: float | None = None) -> tuple[float, float]:
    """Relaxed interval that holds theta(t) for EVERY t in [0, T] [rad], margins included.

    The running extremes of the integrated yaw-rate bounds (``heading_bounds`` gives them at T only).
    """
    return _widened(*_running_extremes(*_yaw_rate_bounds(v0, delta0, vehicle, a0)))


def start_admissible(v0: float, delta0: float, vehicle: VehicleProfile, a0: float | None = None) -> bool:
    """The g-g ellipse at node 0 (and the steering bound): with the best free a(0) = 0, or with a(0) = a0 (the
    a0 variant: ``initial_gg_use`` <= 1). Exact, not a relaxation: the query fixes every value it uses."""
    if not initial_state_admissible(v0, delta0, vehicle):
        return False
    return a0 is None or float(initial_gg_use(v0, delta0, a0, vehicle)) <= 1.0 + GG_START_SLACK


def end_pose_admissible(queries: np.ndarray, vehicle: VehicleProfile) -> np.ndarray:
    """Sound necessary conditions for a batch of queries [N, 5] (a0 variant: [N, 6]) -> [N] bool.

    The g-g ellipse at t = 0, the annulus (a0 variant: also the a0-dependent reach), thetaf inside the heading
    bounds at T, and the end point's bearing inside the cone of headings the path can take: p(T) = integral of
    v [cos theta, sin theta] dt with theta(t) in [lo, hi] for all t, so atan2(yf, xf) lies in [lo, hi] whenever
    hi - lo < pi. The a0 variant adds a constraint to the paper's OCP, so every relaxation of the paper's is one
    of it too; the a0-dependent speed bounds only tighten them.
    """
    q = np.asarray(queries, dtype=np.float64)
    out = np.zeros(len(q), dtype=bool)
    for n, row in enumerate(q):
        v0, delta0 = float(row[0]), float(row[1])
        a0 = float(row[2]) if row.size == 6 else None
        xf, yf, thetaf = (float(x) for x in row[-3:])
        radius = np.hypot(xf, yf)
        if not start_admissible(v0, delta0, vehicle, a0):
            continue
        if not float(r_min(v0, vehicle)) - 1e-9 <= radius <= float(r_max(v0, vehicle)) + 1e-9:
            continue
        if a0 is not None and radius > reach_a0(v0, a0, vehicle):
            continue
        rates = _yaw_rate_bounds(v0, delta0, vehicle, a0)  # one integration for both screens
        th_lo, th_hi = _widened(*_at_horizon(*rates))
        if not th_lo <= thetaf <= th_hi:
            continue
        lo, hi = _widened(*_running_extremes(*rates))
        if hi - lo < np.pi and radius > 1e-6 and not lo <= np.arctan2(yf, xf) <= hi:
            continue
        out[n] = True
    return out


def task_grid(
    v0: float,
    delta0: float,
    grid: SamplingGrid,
    vehicle: VehicleProfile,
    jitter_seed: int | None = None,
    a0: float | None = None,
) -> TaskGrid:
    """All grid endpoints of one (v0, delta0) (a0 variant: (v0, delta0, a0)) inside the reachable annulus, and the
    admissible ones.

    With ``jitter_seed`` every end pose is moved uniformly inside its lattice cell (+- half a step in
    xf, yf and thetaf, drawn from the seed), and the annulus and heading screens judge the moved pose.
    """
    r_lo, r_hi = float(r_min(v0, vehicle)), float(r_max(v0, vehicle))
    n_x = int(np.floor(r_hi / grid.xf_step + 1e-9))
    n_y = int(np.floor(r_hi / grid.yf_step + 1e-9))
    ix = np.arange(-n_x, n_x + 1)
    iy = np.arange(-n_y, n_y + 1)
    thetaf = grid.thetaf_values()
    shape = (ix.size, iy.size, thetaf.size)
    jitter = None
    xf = np.broadcast_to(ix[:, None, None] * grid.xf_step, shape)  # [n_x, n_y, n_theta] m
    yf = np.broadcast_to(iy[None, :, None] * grid.yf_step, shape)
    th = np.broadcast_to(thetaf[None, None, :], shape)
    if jitter_seed is not None:
        steps = np.array([grid.xf_step, grid.yf_step, grid.thetaf_step])
        jitter = np.random.default_rng(jitter_seed).uniform(-0.5, 0.5, (*shape, 3)) * steps
        xf, yf, th = xf + jitter[..., 0], yf + jitter[..., 1], th + jitter[..., 2]
    radius = np.hypot(xf, yf)
    candidate = (radius >= r_lo - 1e-9) & (radius <= r_hi + 1e-9)
    admissible = candidate.copy()
    if not start_admissible(v0, delta0, vehicle, a0):
        admissible[:] = False
    else:
        if a0 is not None:
            admissible &= radius <= reach_a0(v0, a0, vehicle)
        theta_lo, theta_hi = heading_bounds(v0, delta0, vehicle, a0)
        admissible &= (th >= theta_lo) & (th <= theta_hi)
        if max(theta_hi, -theta_lo) < np.pi / 2:
            # v >= 0 and |theta(t)| < pi/2 throughout (the bound holds at every t): x never decreases.
            admissible &= xf >= 0.0
    return TaskGrid(float(v0), float(delta0), ix, iy, thetaf, grid.xf_step, grid.yf_step, candidate, admissible, jitter,
                    None if a0 is None else float(a0))  # fmt: skip


def steering_edge(v0: float, vehicle: VehicleProfile, edge: float = 0.995) -> float:
    """The largest |delta0| [rad] of the continuous preset at speed ``v0``: ``edge`` of the initial steering
    limit in lateral acceleration, a_lat0 = v0^2 tan(delta0) / l_wb = edge * the limit's (capped by delta_max)."""
    # In tan(delta) space directly (not tan(initial_steering_limit)): the arctan / tan round trip moves some
    # tasks' delta0 by 1 ulp, and the continuous dataset's tasks must stay exactly what they were.
    tan_max = np.tan(vehicle.delta_max_rad)
    if v0 > 0:
        tan_max = min(tan_max, vehicle.a_max_lat_m_s2 * vehicle.wheelbase_m / v0**2)
    return float(np.arctan(edge * tan_max))
