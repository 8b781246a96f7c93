"""The paper's analytic baseline (Section III-C, Tables II-IV): jerk-optimal quintic motion primitives.

Each query ``(v0, delta0, xf, yf, thetaf)`` becomes two independent fifth-order polynomials in time, one
longitudinal ``s(t)`` and one lateral ``d(t)``, on a straight reference path along the vehicle's x axis:
the semi-analytic primitives of Werling et al. (2010) and Trauth et al. (2024) that the Frenetix planner
samples. A quintic with fixed position, speed and acceleration at both ends is the minimiser of the
integrated squared jerk of that coordinate, so ``s`` and ``d`` are each jerk-optimal, but they are
optimal for a point mass with decoupled axes, not for the kinematic single-track model of the OCP.

Boundary conditions (T = ``HORIZON_S``):

* longitudinal: ``s(0) = 0``, ``s'(0) = v0``, ``s''(0) = 0``; ``s(T) = xf``, ``s'(T) = v_final``,
  ``s''(T) = 0``. A query does not fix the initial acceleration (the OCP leaves ``a(0)`` free), so the
  primitive starts unaccelerated, as a planner without a measured acceleration would. ``v_final`` is the
  terminal speed: pass the one the OCP found (the dataset's ``trajectories[:, -1, 2]``). Without it the
  constant-acceleration speed ``2 xf / T - v0`` clipped to ``[v_min, v_max]`` is used: the speed at which
  a uniformly accelerated motion covers ``xf`` in ``T``.
* lateral: ``d(0) = 0``, ``d'(0) = 0`` (the initial heading is 0), ``d''(0) = v0^2 tan(delta0) / l``, the
  lateral acceleration of the kinematic model at ``t = 0`` (for a zero heading it is ``v theta'`` with
  ``theta' = v tan(delta) / l``), so that the primitive's initial curvature, and hence its initial steering
  angle, is ``delta0``; ``d(T) = yf``, ``d''(T) = 0`` (with ``s''(T) = 0`` this gives zero terminal
  curvature, the OCP's ``delta(T) = 0``) and ``d'(T)`` by ``match_heading``:

  - ``match_heading=False`` (default, the baseline of the paper's Table II as its issue describes it):
    ``d'(T) = 0``, zero terminal lateral speed. Every primitive ends parallel to the reference path, so
    the end heading is 0 whatever ``thetaf`` asks for: the classical lane-aligned Frenet primitive. It is
    what the paper compares against and is why the analytic error grows with ``|thetaf|`` (Table III).
  - ``match_heading=True``: the terminal velocity vector is ``v_final (cos thetaf, sin thetaf)``, i.e.
    ``s'(T) = v_final cos(thetaf)`` and ``d'(T) = v_final sin(thetaf)``. The end heading is exactly
    ``thetaf`` and the end speed exactly ``v_final``. This replaces ``s'(T) = v_final`` and
    ``d'(T) = v_final tan(thetaf)``: that variant also ends at heading ``thetaf`` for ``|thetaf| < pi / 2``,
    but its end speed ``v_final / cos(thetaf)`` grows without bound towards 90 degrees (7.7 v_final at
    1.44 rad) and beyond ``pi / 2`` (the grid goes to 1.6 rad) its heading flips to ``thetaf - pi``. The
    price of matching the heading is coupling: ``s`` now depends on ``thetaf``, and for
    ``|thetaf| > pi / 2`` the longitudinal speed must end negative, which the ``forward`` check rejects (a
    polynomial over a straight reference along x cannot turn further than 90 degrees while driving
    forwards along it).

States on ``TIME_GRID`` in SPEC order ``[x, y, v, delta, theta]``: ``x = s``, ``y = d``,
``v = hypot(s', d')``, ``theta = atan2(d', s')``, ``delta = atan(l kappa)`` with the path curvature
``kappa = (s' d'' - d' s'') / v^3`` and ``l`` the wheelbase. Where ``v < V_EPS_M_S`` (standing, e.g. at
``t = 0`` for ``v0 = 0`` or at ``T`` for ``v_final = 0``) curvature and heading are undefined; there the
steering angle and the heading hold their last defined values (``delta0`` and 0 at ``t = 0``).

Feasibility checks, as a sampling planner such as Frenetix applies them, each an [N] bool in ``checks``
(``valid`` is their conjunction); all bounds come from the vehicle profile passed in (``mp_rbfn.kernel.vehicle``):

* ``velocity``: ``v_min <= v <= v_max`` at every node.
* ``forward``: ``s' >= 0`` at every node (no driving backwards along the reference).
* ``acceleration``: tangential acceleration ``a = dv/dt = (s' s'' + d' d'') / v`` within
  ``[a_min, a_max_long * min(1, v_s / v)]`` (paper eq. 3: the engine-power limit above ``v_s``).
* ``lateral_acceleration``: ``|v^2 kappa| <= a_max_lat``.
* ``steering``: ``|delta| <= delta_max``.
* ``steering_rate``: ``|d delta / dt| <= v_delta_max`` by forward differences on the grid.
* ``yaw_rate``: ``|v kappa| <= sqrt(a_max_lat tan(delta_max) / l)`` (``yaw_rate_limit``, 1.71 rad/s):
  the bound the lateral-acceleration and steering checks imply (at speed v they give
  ``|v kappa| <= min(a_max_lat / v, v tan(delta_max) / l)``, whose maximum over v this is). Reported for
  planners that bound the yaw rate; up to the rounding tolerance it cannot reject a primitive that both of
  those accept, so it does not change ``valid``.
* ``jerk``: ``|j_long| <= j_long_max`` with ``j_long = da/dt`` (the OCP's control), in closed form
  ``(s''^2 + s' s''' + d''^2 + d' d''' - a^2) / v`` (``s'''`` where the vehicle stands).

A small tolerance ``CHECK_TOL`` absorbs rounding at active bounds (a straight constant-speed primitive at
exactly ``v_max`` is feasible). Everything is vectorised over the batch: the 6x6 boundary-value systems
are solved in closed form (fixed T), and the polynomials and their derivatives are evaluated by matrix
products with precomputed bases of the time grid, in blocks of ``_BLOCK`` queries (a loop over blocks,
not queries) so that the temporaries stay in cache.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mp_rbfn.kernel.contract import DT_S, HORIZON_S, TIME_GRID, lateral_acceleration
from mp_rbfn.kernel.vehicle import VehicleProfile

V_EPS_M_S = 1e-3  # below this speed the vehicle counts as standing (curvature, steering undefined)
CHECK_TOL = 1e-6  # absolute slack on every bound, in the bound's unit

CHECK_NAMES: tuple[str, ...] = (
    "velocity",
    "forward",
    "acceleration",
    "lateral_acceleration",
    "steering",
    "steering_rate",
    "yaw_rate",
    "jerk",
)


@dataclass(frozen=True)
class AnalyticResult:
    """Analytic primitives of a batch of N queries.

    ``trajectories``: [N, 31, 5] float64 in SPEC order ``[x, y, v, delta, theta]`` on ``TIME_GRID``.
    ``valid``: [N] bool, all checks passed. ``checks``: name -> [N] bool, one per feasibility check
    (``CHECK_NAMES``). ``long_coeffs`` / ``lat_coeffs``: [N, 6] coefficients of ``s(t)`` / ``d(t)`` in
    increasing powers of t [s] (``np.polynomial.polynomial`` order). ``v_final``: [N] the terminal
    speeds used (given or heuristic).
    """

    trajectories: np.ndarray
    valid: np.ndarray
    checks: dict[str, np.ndarray]
    long_coeffs: np.ndarray
    lat_coeffs: np.ndarray
    v_final: np.ndarray

    @property
    def valid_share(self) -> float:
        return float(self.valid.mean()) if self.valid.size else float("nan")


def quintic_coefficients(
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    p1: np.ndarray,
    v1: np.ndarray,
    a1: np.ndarray,
    horizon_s: float = HORIZON_S,
) -> np.ndarray:
    """[N, 6] coefficients (increasing powers) of the quintic with the given value, first and second
    derivative at t = 0 and t = ``horizon_s``: the closed-form solution of the 6x6 boundary-value system.

    With ``c0..c2`` fixed by the start, the end conditions leave, for the residuals of a motion that
    keeps its initial acceleration, ``h = p1 - (p0 + v0 T + a0 T^2 / 2)``, ``w = v1 - (v0 + a0 T)``,
    ``b = a1 - a0``: ``c3 = (10 h - 4 w T + b T^2 / 2) / T^3``, ``c4 = (-15 h + 7 w T - b T^2) / T^4``,
    ``c5 = (6 h - 3 w T + b T^2 / 2) / T^5``.
    """
    t = float(horizon_s)
    p0, v0, a0, p1, v1, a1 = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (p0, v0, a0, p1, v1, a1)))
    h = p1 - (p0 + t * v0 + 0.5 * t * t * a0)
    w = (v1 - (v0 + t * a0)) * t
    b = (a1 - a0) * (t * t)
    out = np.empty((*p0.shape, 6))
    out[..., 0] = p0
    out[..., 1] = v0
    out[..., 2] = 0.5 * a0
    out[..., 3] = (10.0 * h - 4.0 * w + 0.5 * b) / t**3
    out[..., 4] = (-15.0 * h + 7.0 * w - b) / t**4
    out[..., 5] = (6.0 * h - 3.0 * w + 0.5 * b) / t**5
    return out


def _derivative_basis(times: np.ndarray) -> np.ndarray:
    """[6, 4 * M]: columns are d^k/dt^k t^j for k = 0..3 (blocks of M samples), rows j = 0..5."""
    t = np.asarray(times, dtype=np.float64)
    powers = np.arange(6)
    blocks = []
    for k in range(4):
        # d^k/dt^k t^j = j! / (j - k)! t^(j - k) for j >= k, else 0
        falling = np.ones(6)
        for i in range(k):
            falling *= powers - i
        exponent = np.clip(powers - k, 0, None)
        blocks.append(np.where(powers[:, None] >= k, falling[:, None] * t[None, :] ** exponent[:, None], 0.0))
    return np.concatenate(blocks, axis=1)


_BASIS = _derivative_basis(TIME_GRID)  # [6, 4M]
_POS_BASIS = np.ascontiguousarray(_BASIS[:, : TIME_GRID.size])  # [6, M]: the polynomial itself
_DERIV_BASIS_T = np.ascontiguousarray(_BASIS[:, TIME_GRID.size :].T)  # [3M, 6]: 1st to 3rd derivative
_NODE = np.arange(TIME_GRID.size)[:, None]
_BLOCK = 512  # queries per vectorised block: its ~25 [M, B] temporaries (127 KB each) stay in cache


def _evaluate_block(
    long_c: np.ndarray,
    lat_c: np.ndarray,
    delta0: np.ndarray,
    vehicle: VehicleProfile,
    traj: np.ndarray,
    checks: dict[str, np.ndarray],
    rows: slice,
) -> None:
    """States and checks of one block of B queries.

    Positions are evaluated query-major straight into ``traj``; derivatives time-major ([M, B]) so that
    the reductions over time are elementwise and cheap; the three derived states are transposed once.
    """
    b = long_c.shape[0]
    m = TIME_GRID.size
    traj[..., 0] = long_c @ _POS_BASIS
    traj[..., 1] = lat_c @ _POS_BASIS
    # One product for both axes: [3M, 6] @ [6, 2B]; rows (k - 1) M .. k M hold the k-th time derivative.
    ev = _DERIV_BASIS_T @ np.concatenate([long_c, lat_c]).T
    s1, s2, s3 = (ev[k * m : (k + 1) * m, :b] for k in range(3))
    d1, d2, d3 = (ev[k * m : (k + 1) * m, b:] for k in range(3))

    v = np.sqrt(s1 * s1 + d1 * d1)
    all_moving = bool(v.min() >= V_EPS_M_S)
    with np.errstate(divide="ignore"):
        inv_v = 1.0 / v
    moving = v >= V_EPS_M_S if not all_moving else None
    if moving is not None:
        inv_v[~moving] = 0.0
    a_lat = (s1 * d2 - d1 * s2) * inv_v  # v^2 kappa: the acceleration normal to the path
    yaw_rate = a_lat * inv_v  # v kappa
    delta = np.arctan((vehicle.wheelbase_m * yaw_rate) * inv_v)
    a_t = (s1 * s2 + d1 * d2) * inv_v  # dv/dt
    # j = da/dt = (s2^2 + d2^2 - a^2 + s1 s3 + d1 d3) / v, where s2^2 + d2^2 - a^2 = a_lat^2.
    jerk = (a_lat * a_lat + s1 * s3 + d1 * d3) * inv_v
    theta = np.arctan2(d1, s1)
    if moving is not None:
        still = ~moving
        a_t[still] = s2[still]
        jerk[still] = s3[still]
        # Standing: steering angle and heading hold their last defined values (delta0 and 0 at t = 0).
        delta[0] = np.where(moving[0], delta[0], delta0)
        theta[0] = np.where(moving[0], theta[0], 0.0)
        moving[0] = True
        last = np.maximum.accumulate(np.where(moving, _NODE, 0), axis=0)
        delta = np.take_along_axis(delta, last, axis=0)
        theta = np.take_along_axis(theta, last, axis=0)
    traj[..., 2] = v.T
    traj[..., 3] = delta.T
    traj[..., 4] = theta.T

    tol = CHECK_TOL
    v_switch = vehicle.v_switch_m_s
    # a <= a_max * min(1, v_s / v)  <=>  a * max(v, v_s) <= a_max * v_s  (v >= 0)
    a_up = (a_t * np.maximum(v, v_switch)).max(axis=0) <= vehicle.a_max_long_m_s2 * v_switch + tol
    # On the uniform grid |d delta / dt| <= bound  <=>  |delta step| <= bound * dt.
    step = np.diff(delta, axis=0)
    checks["velocity"][rows] = (v.max(axis=0) <= vehicle.v_max_m_s + tol) & (v.min(axis=0) >= vehicle.v_min_m_s - tol)
    checks["forward"][rows] = s1.min(axis=0) >= -tol
    checks["acceleration"][rows] = a_up & (a_t.min(axis=0) >= vehicle.a_min_m_s2 - tol)
    checks["lateral_acceleration"][rows] = _within(a_lat, vehicle.a_max_lat_m_s2 + tol)
    checks["steering"][rows] = _within(delta, vehicle.delta_max_rad + tol)
    checks["steering_rate"][rows] = _within(step, (vehicle.v_delta_max_rad_s + tol) * DT_S)
    checks["yaw_rate"][rows] = _within(yaw_rate, yaw_rate_limit(vehicle) + tol)
    checks["jerk"][rows] = _within(jerk, vehicle.j_long_max_m_s3 + tol)


def _within(x: np.ndarray, bound: float) -> np.ndarray:
    """[B] bool: ``|x| <= bound`` at every node of the time-major [M, B] array."""
    return (x.max(axis=0) <= bound) & (x.min(axis=0) >= -bound)


def yaw_rate_limit(vehicle: VehicleProfile) -> float:
    """The yaw-rate bound [rad/s] implied by the lateral-acceleration and steering limits.

    At speed v they give ``|v kappa| <= min(a_max_lat / v, v tan(delta_max) / l)``; its largest value over
    all speeds, where both are equal, is ``sqrt(a_max_lat tan(delta_max) / l)`` (1.71 rad/s here).
    """
    return float(np.sqrt(vehicle.a_max_lat_m_s2 * np.tan(vehicle.delta_max_rad) / vehicle.wheelbase_m))


def default_final_speed(queries: np.ndarray, vehicle: VehicleProfile) -> np.ndarray:
    """[N] heuristic terminal speed: uniform acceleration over ``xf`` in T, ``2 xf / T - v0``, clipped to
    ``[v_min, v_max]``."""
    q = np.asarray(queries, dtype=np.float64)
    return np.clip(2.0 * q[:, 2] / HORIZON_S - q[:, 0], vehicle.v_min_m_s, vehicle.v_max_m_s)


def analytic_primitives(
    queries: np.ndarray,
    v_final: np.ndarray | None = None,
    *,
    match_heading: bool = False,
    vehicle: VehicleProfile,
) -> AnalyticResult:
    """Quintic longitudinal/lateral primitives of ``queries`` [N, 5] and their feasibility (module doc).

    ``v_final``: [N] terminal speeds (the OCP's, from the dataset), or None for ``default_final_speed``.
    ``match_heading``: end at heading ``thetaf`` (True) or parallel to the x axis (False, the paper's
    baseline). Only valid for the module's fixed ``TIME_GRID`` / ``HORIZON_S``.
    """
    q = np.asarray(queries, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 5:
        raise ValueError(f"queries must have shape [N, 5], got {list(q.shape)}")
    n = q.shape[0]
    if v_final is None:
        vf = default_final_speed(q, vehicle)
    else:
        vf = np.asarray(v_final, dtype=np.float64).reshape(-1)
        if vf.shape != (n,):
            raise ValueError(f"v_final must have shape [{n}], got {list(np.shape(v_final))}")
    v0, delta0, xf, yf, thetaf = q.T
    zero = np.zeros(n)

    if match_heading:
        s_end_speed, d_end_speed = vf * np.cos(thetaf), vf * np.sin(thetaf)
    else:
        s_end_speed, d_end_speed = vf, zero
    long_c = quintic_coefficients(zero, v0, zero, xf, s_end_speed, zero)
    lat_c = quintic_coefficients(zero, zero, lateral_acceleration(v0, delta0, vehicle), yf, d_end_speed, zero)

    traj = np.empty((n, TIME_GRID.size, 5))
    checks = {name: np.empty(n, dtype=bool) for name in CHECK_NAMES}
    # Blocks of queries keep the ~30 [M, block] temporaries in cache; every block is fully vectorised.
    for lo in range(0, n, _BLOCK):
        hi = min(lo + _BLOCK, n)
        _evaluate_block(long_c[lo:hi], lat_c[lo:hi], delta0[lo:hi], vehicle, traj[lo:hi], checks, slice(lo, hi))
    valid = np.logical_and.reduce([checks[name] for name in CHECK_NAMES]) if n else np.zeros(0, dtype=bool)
    return AnalyticResult(
        trajectories=traj, valid=valid, checks=checks, long_coeffs=long_c, lat_coeffs=lat_c, v_final=vf
    )


def rejection_counts(result: AnalyticResult) -> dict[str, int]:
    """How many primitives each check rejects (a primitive may fail several)."""
    return {name: int((~ok).sum()) for name, ok in result.checks.items()}
