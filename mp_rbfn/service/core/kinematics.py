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

import functools
import itertools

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
    n, samples = t.shape[0], t.shape[1]
    veh = vehicle
    f32 = np.float32
    # Every per-sample series whose largest value a term needs, time-major in one buffer [rows, N] (the samples of a
    # trajectory along a column, every row N contiguous values): one maximum.reduceat gives all seven maxima in one
    # numpy call. A batch of 1-50 trajectories spends its time in the ~1-3 us each numpy call costs, not in the
    # arithmetic; the float32 operations on each value are the same, in the same order, as computing each term on
    # its own (max |x|, and -min x as max -x, are exact), so the answers are bit for bit the same.
    edges, spans = _layout(samples)
    rows = np.empty((spans[-1][1], n), dtype=np.float32)
    v, delta, step, jerk, neg_a, neg_v, lat = [rows[a:b] for a, b in spans]
    np.copyto(rows[: 2 * samples].reshape(2, samples, n), t[..., 2:4].transpose(2, 1, 0))
    # The mean accelerations between nodes, (a[k] + a[k+1]) / 2 [30, N], with their first and last repeated:
    # ``before`` / ``after`` are the mean left / right of each node (node 0: right; node 30: left).
    padded = np.empty((samples + 1, n), dtype=np.float32)
    mid_a = padded[1:samples]
    np.subtract(v[1:], v[:-1], out=mid_a)
    mid_a *= f32(1.0 / dt)
    padded[0], padded[samples] = mid_a[0], mid_a[-1]
    before, after = padded[:samples], padded[1:]
    if samples > 2:
        np.subtract(mid_a[1:], mid_a[:-1], out=jerk)  # * dt: (j[k] + j[k-1]) / 2
    else:  # no second difference: the term is 0 (this value / its bound - 1)
        jerk[...] = f32(dt * veh.j_long_max_m_s3)
    np.subtract(delta[1:], delta[:-1], out=step)
    # a at each node: within half a step's jerk (dt j_max / 2) of both neighbouring means; take the value of
    # that interval closest to 0 (sound: never more than the OCP solution's |a|), the mean where it is empty.
    half = f32(0.5 * dt * veh.j_long_max_m_s3)
    lo = np.maximum(before, after)
    lo -= half
    hi = np.minimum(before, after)
    hi += half
    a = np.maximum(lo, f32(0.0))
    np.minimum(a, hi, out=a)
    empty = lo > hi
    if empty.any():  # masked copy, not boolean indexing of three arrays (the same values where empty)
        np.copyto(a, f32(0.5) * (before + after), where=empty)
    # (a / a_long_bar)^2 = (a / a_max)^2 * max(1, v / v_s)^2 when accelerating (eq. 3), (a / a_max)^2 braking
    scale = np.maximum(v, f32(veh.v_switch_m_s))
    scale *= f32(1.0 / (veh.v_switch_m_s * veh.a_max_long_m_s2))
    np.copyto(scale, f32(1.0 / veh.a_max_long_m_s2), where=a <= 0)
    a *= scale
    a *= a
    np.maximum(delta, f32(-1.5), out=lat)  # clip to +-1.5 rad (past the tangent's pole)
    np.minimum(lat, f32(1.5), out=lat)
    np.tan(lat, out=lat)
    lat *= v
    lat *= v
    lat *= f32(1.0 / (veh.wheelbase_m * veh.a_max_lat_m_s2))
    lat *= lat
    lat += a
    signed = rows[spans[1][0] : spans[3][1]]
    np.abs(signed, out=signed)  # |delta|, |step|, |jerk|
    if n <= _REDUCEAT_ROWS:  # [7, N]: max v, |delta|, |step|, |jerk|, -a, -v, lat
        np.negative(mid_a, out=neg_a)
        np.negative(v, out=neg_v)
        top = np.maximum.reduceat(rows, edges, axis=0)
    else:  # reduceat along the samples is ~2x a plain reduction per value: for many trajectories, one per series
        top = np.empty((len(spans), n), dtype=np.float32)
        for row, (first, stop) in enumerate(spans):
            if row in (4, 5):  # -min a, -min v: the same values as max -a, max -v without negating every sample
                np.negative(np.minimum.reduce(mid_a if row == 4 else v, axis=0), out=top[row])
            else:
                np.maximum.reduce(rows[first:stop], axis=0, out=top[row])
    return _terms(top, veh, dt)


def _terms(top: np.ndarray, veh: VehicleProfile, dt: float) -> np.ndarray:
    """The TERMS rows of one [6, N] float32 array from the series' maxima ``top`` (``_violation_rows``), each
    normalised by its bound and clipped at 0; ``top`` is used up."""
    top[2] /= f32_(dt)  # the steering rate: max |step| / dt
    np.negative(top[5], out=top[5])  # min v (max -v, negated back: a NaN keeps its sign)
    np.subtract(f32_(veh.v_min_m_s), top[5], out=top[5])  # v_min - min v
    top[6] = np.sqrt(top[6])  # the g-g ellipse: sqrt of its largest value
    bounds = _bounds(veh, dt)[:, None]
    np.divide(top[:6], bounds, out=top[:6])
    top[:5] -= f32_(1.0)
    top[6] -= f32_(1.0)
    out = top[_ORDER]
    np.maximum(top[5], top[0], out=out[1])  # speed: below v_min or above v_max
    np.maximum(out, f32_(0.0), out=out)
    return out


f32_ = np.float32
# Up to this many trajectories one maximum.reduceat takes the seven maxima (one numpy call instead of seven).
_REDUCEAT_ROWS = 64


@functools.lru_cache(maxsize=8)
def _layout(samples: int) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """The series of ``_violation_rows``' buffer for trajectories of ``samples`` nodes: their first rows (for
    reduceat) and [start, stop) rows: v, delta, step, jerk, -a, -v, lat (the jerk one row when samples < 3)."""
    lengths = [samples, samples, samples - 1, max(samples - 2, 1), samples - 1, samples, samples]
    stops = list(itertools.accumulate(lengths))
    spans = list(zip([0, *stops[:-1]], stops, strict=True))
    return np.array([first for first, _ in spans]), spans


# The rows of ``top`` in TERMS order (steering, speed (set from rows 5 and 0), steering_rate, jerk, braking, gg).
_ORDER = np.array([1, 0, 2, 3, 4, 6])


@functools.lru_cache(maxsize=16)
def _bounds(veh: VehicleProfile, dt: float) -> np.ndarray:
    """float32 [6]: what rows 0-5 of ``top`` are divided by (v_max, delta_max, v_delta_max, dt j_max, |a_min|, v_max),
    each as the float32 a Python float divisor of a float32 array becomes."""
    return np.array(
        [veh.v_max_m_s, veh.delta_max_rad, veh.v_delta_max_rad_s, dt * veh.j_long_max_m_s3, abs(veh.a_min_m_s2),
         veh.v_max_m_s], dtype=np.float32,
    )  # fmt: skip


def kinematic_violation(trajectories: np.ndarray, vehicle: VehicleProfile) -> np.ndarray:
    """[N] float32 >= 0: the largest normalised violation of any OCP constraint (see the module docstring).

    Non-finite trajectories score inf.
    """
    if len(trajectories) == 0:
        return np.zeros(0, dtype=np.float32)
    worst: np.ndarray = _violation_rows(trajectories, vehicle, DT_S).max(axis=0)
    worst[~np.isfinite(worst)] = np.inf
    return worst
