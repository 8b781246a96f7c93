"""``kinematic_violation``: how far a predicted trajectory breaks the OCP's constraints (SPEC "Answers a planner
can trust"), vectorised numpy over a batch ``[N, 31, 5]`` (STATE_ORDER ``[x, y, v, delta, theta]``).

Each constraint's violation is normalised by its bound, and a trajectory's ``kinematic_violation`` is the largest
over constraints and samples, each bound that of the answering model's vehicle profile (0: none; 0.1: some
constraint is exceeded by 10 % of its bound):

- steering ``|delta| <= delta_max`` at every sample: ``|delta| / delta_max - 1``;
- speed ``v_min <= v <= v_max``: ``(v_min - v) / v_max`` and ``v / v_max - 1``;
- steering rate ``|v_delta| <= v_delta_max``, ``v_delta`` by first differences of delta (exact for the OCP's
  zero-order-hold steering rate);
- longitudinal jerk ``|j_long| <= j_long_max`` by second differences of v (the OCP's Heun step makes
  ``v[k+1] - 2 v[k] + v[k-1] = dt^2 (j[k] + j[k-1]) / 2``, so OCP solutions meet it exactly);
- braking ``a >= a_min``, ``a`` by first differences of v (the mean of two nodes' ``a``);
- the g-g ellipse ``(a / a_long_bar(a, v))^2 + (v^2 tan(delta) / l / a_lat_max)^2 <= 1`` at every sample:
  ``sqrt(ellipse) - 1``. ``a`` at a node is not in the trajectory; the jerk bound puts it within
  ``dt j_max / 2`` of both neighbouring first differences, and the value of that interval nearest 0 is used
  (so an OCP solution is never judged by a larger ``|a|`` than its own).

Computed in float32. The OCP's own solutions score below ``1e-4`` (float32 rounding);
``feasible_only`` grid requests drop trajectories above ``KINEMATIC_TOLERANCE``.
"""

from __future__ import annotations

import numpy as np

from mp_rbfn.kernel.contract import DT_S
from mp_rbfn.kernel.vehicle import VehicleProfile

# feasible_only drops trajectories whose kinematic_violation exceeds this (5 % of a bound).
KINEMATIC_TOLERANCE = 0.05
TERMS = ("steering", "speed", "steering_rate", "jerk", "braking", "gg_ellipse")


def violation_terms(trajectories: np.ndarray, vehicle: VehicleProfile, dt: float = DT_S) -> dict[str, np.ndarray]:
    """Per constraint (``TERMS``), the largest normalised violation of each trajectory: [N] float32, >= 0."""
    return dict(zip(TERMS, _violation_rows(trajectories, vehicle, dt), strict=True))


def _violation_rows(trajectories: np.ndarray, vehicle: VehicleProfile, dt: float) -> np.ndarray:
    """``violation_terms`` as the rows of one [len(TERMS), N] float32 array."""
    t = np.asarray(trajectories, dtype=np.float32)
    # Time-major [2, 31, N]: every difference and every reduction over the samples works on contiguous rows of N
    # values (reducing the 31 samples of each trajectory along the last axis was ~3x slower; the same float32
    # operations in the same order, so the same values).
    vd = np.ascontiguousarray(t[..., 2:4].transpose(2, 1, 0))
    v, delta = vd[0], vd[1]
    veh = vehicle
    f32 = np.float32
    mid_a = v[1:] - v[:-1]
    mid_a *= f32(1.0 / dt)  # [30, N]: (a[k] + a[k+1]) / 2
    jerk = mid_a[1:] - mid_a[:-1]  # [29, N] * dt: (j[k] + j[k-1]) / 2
    step = delta[1:] - delta[:-1]
    rate = np.abs(step).max(axis=0) / dt  # [N]; |x| max = max(max x, -min x), exactly, in two passes instead of four
    # a at each node: within half a step's jerk (dt j_max / 2) of both neighbouring means; take the value of
    # that interval closest to 0 (sound: never more than the OCP solution's |a|), the mean where it is empty.
    half = f32(0.5 * dt * veh.j_long_max_m_s3)
    before = np.concatenate([mid_a[:1], mid_a], axis=0)  # [31, N]: the mean left of node k (k = 0: right)
    after = np.concatenate([mid_a, mid_a[-1:]], axis=0)
    lo = np.maximum(before, after)
    lo -= half
    hi = np.minimum(before, after)
    hi += half
    a = np.minimum(np.maximum(lo, f32(0.0)), hi)
    empty = lo > hi
    if empty.any():  # masked copy, not boolean indexing of three arrays (the same values where empty)
        np.copyto(a, f32(0.5) * (before + after), where=empty)
    # (a / a_long_bar)^2 = (a / a_max)^2 * max(1, v / v_s)^2 when accelerating (eq. 3), (a / a_max)^2 braking
    scale = np.maximum(v, f32(veh.v_switch_m_s))
    scale *= f32(1.0 / (veh.v_switch_m_s * veh.a_max_long_m_s2))
    np.copyto(scale, f32(1.0 / veh.a_max_long_m_s2), where=a <= 0)
    a *= scale
    a *= a
    lat = np.clip(delta, -1.5, 1.5)
    np.tan(lat, out=lat)
    lat *= v
    lat *= v
    lat *= f32(1.0 / (veh.wheelbase_m * veh.a_max_lat_m_s2))
    lat *= lat
    lat += a
    ellipse = np.sqrt(lat.max(axis=0))
    return _terms(v, delta, mid_a, jerk, rate, ellipse, veh, dt)


def _terms(
    v: np.ndarray,
    delta: np.ndarray,
    mid_a: np.ndarray,
    jerk: np.ndarray,
    rate: np.ndarray,
    ellipse: np.ndarray,
    veh: VehicleProfile,
    dt: float,
) -> np.ndarray:
    """The TERMS rows of one [6, N] float32 array, each clipped at 0 (one array: a batch of 50 spends its time in
    the ~3 us each numpy call costs, not in the arithmetic)."""
    out = np.empty((len(TERMS), v.shape[1]), dtype=np.float32)
    steering, speed, steering_rate, jerk_term, braking, gg = out
    np.divide(np.abs(delta).max(axis=0), veh.delta_max_rad, out=steering)
    np.divide(rate, veh.v_delta_max_rad_s, out=steering_rate)
    if len(jerk):
        np.divide(np.abs(jerk).max(axis=0), dt * veh.j_long_max_m_s3, out=jerk_term)
    else:
        jerk_term[:] = 1.0
    np.divide(-mid_a.min(axis=0), abs(veh.a_min_m_s2), out=braking)
    gg[:] = ellipse
    out[0] -= 1.0
    out[2:] -= 1.0
    np.maximum((veh.v_min_m_s - v.min(axis=0)) / veh.v_max_m_s, v.max(axis=0) / veh.v_max_m_s - 1.0, out=speed)
    np.maximum(out, 0.0, out=out)
    return out


def kinematic_violation(trajectories: np.ndarray, vehicle: VehicleProfile) -> np.ndarray:
    """[N] float32 >= 0: the largest normalised violation of any OCP constraint (see the module docstring).

    Non-finite trajectories score inf.
    """
    if len(trajectories) == 0:
        return np.zeros(0, dtype=np.float32)
    worst: np.ndarray = _violation_rows(trajectories, vehicle, DT_S).max(axis=0)
    worst[~np.isfinite(worst)] = np.inf
    return worst
