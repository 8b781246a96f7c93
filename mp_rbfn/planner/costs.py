"""Costs and hard checks of candidate trajectories, vectorised over all candidates ``[N, 31, 5]``
(STATE_ORDER ``[x, y, v, delta, theta]``, the global frame).

Hard checks (a failing candidate is rejected):

- kinematics: |delta| <= 1 rad and v^2 tan|delta| / wheelbase <= 4.9 m/s^2 * 1.05 at every sample, v >= 0,
  and the heading follows the steering: each 0.1 s heading change within RESIDUAL_LIMIT_RAD of what
  theta' = v tan(delta) / wheelbase gives (``heading_residual``). A safety net against model extrapolation:
  OCP solutions keep all of these; the default model breaks them mostly where it was not trained (at speeds
  above ~11 m/s the paper's grid holds only delta0 = 0, so every query with delta0 != 0 there extrapolates);
- road: every corner of the footprint stays within the scenario's drivable band at every sample (or, if
  the ego is already over an edge, gets no further over it);
- collision: no disc of the ego's footprint overlaps a disc of another vehicle's footprint at any sample,
  the others predicted at constant velocity.

Costs (each a weight of ``CostWeights`` times a term; the planner picks the smallest sum):

- ``velocity``: mean over samples of (v - v_ref)^2, v_ref the desired speed, capped in curves;
- ``lateral``: mean over samples of d^2, d the rear axle's lateral offset from the reference path;
- ``lateral_end``: d^2 at the last sample;
- ``heading``: mean over samples of (theta - path tangent)^2;
- ``proximity``: mean over samples of exp(-clearance / proximity_scale_m), the disc clearance to the nearest
  other vehicle;
- ``lateral_acceleration``: mean over samples of (v^2 tan(delta) / wheelbase)^2 (comfort).

The checks run cheapest first and each only on the candidates that passed the ones before, so the exact
footprint-on-road projection runs on the survivors only.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from mp_rbfn.kernel.contract import DT_S, TIME_GRID, lateral_acceleration
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.planner.geometry import Footprint, Projection, footprint_clearance, wrap_angle
from mp_rbfn.planner.scenarios import A_LAT_SLACK, Scenario

X, Y, V, DELTA, THETA = range(5)  # STATE_ORDER
REJECTIONS = ("kinematics", "collision", "road")  # indices of rejected_by (checked: kinematics, road, collision)
# The heading may depart from theta' = v tan(delta) / L by this much per 0.1 s (kinematics_ok).
RESIDUAL_LIMIT_RAD = 0.01
FALLBACK_PENALTY = 100.0  # cost per unit of kinematic excess when nothing is feasible
Obstacles = list[tuple[np.ndarray, Footprint]]  # per other vehicle: its poses [31, 3] and its footprint
TERMS = ("velocity", "lateral", "lateral_end", "heading", "proximity", "lateral_acceleration")


@dataclass(frozen=True)
class CostWeights:
    """Weights of the cost terms (see the module docstring); units per (m/s)^2, m^2, m^2, rad^2, 1, (m/s^2)^2.

    The defaults trade a lane change (lateral offsets of 3.5 m: ~7) against following a vehicle at half the
    desired speed (~100): overtaking wins; the proximity term (up to 50 when touching) keeps a margin.
    """

    velocity: float = 1.0
    lateral: float = 0.3
    lateral_end: float = 0.3
    heading: float = 30.0
    proximity: float = 50.0
    proximity_scale_m: float = 1.5
    lateral_acceleration: float = 0.1

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass
class Evaluation:
    """Per candidate: ``total`` cost (inf where rejected), each weighted term (NaN where not computed), the
    first hard check it failed (``rejected_by``: -1 none, else an index into REJECTIONS), the smallest disc
    clearance to the other vehicles (inf: none or not computed) and ``relaxed``: for the candidates that fail
    only the kinematic check, their cost plus FALLBACK_PENALTY times their ``kinematic_excess`` (computed
    only when no candidate passes everything; else inf). ``collision_s``: the time spent checking collisions [s]
    (the rest of ``evaluate`` is the other checks and the costs)."""

    total: np.ndarray
    terms: dict[str, np.ndarray]
    rejected_by: np.ndarray
    clearance: np.ndarray
    relaxed: np.ndarray
    collision_s: float = 0.0

    @property
    def feasible(self) -> np.ndarray:
        out: np.ndarray = self.rejected_by < 0
        return out

    def counts(self) -> dict[str, int]:
        return {name: int(np.sum(self.rejected_by == i)) for i, name in enumerate(REJECTIONS)}


def heading_residual(traj: np.ndarray, vehicle: VehicleProfile = PAPER) -> np.ndarray:
    """[N, 30] how far each 0.1 s heading change departs from the kinematic model the OCP integrates,
    theta' = v tan(delta) / wheelbase (trapezoidal rule) [rad]. OCP solutions give ~1e-5 rad; the default
    model's predictions ~0.005 rad where it was trained and 0.01-0.04 rad where it extrapolates."""
    v, delta, theta = (traj[..., i].astype(np.float64) for i in (V, DELTA, THETA))
    rate = v * np.tan(np.clip(delta, -1.5, 1.5)) / vehicle.wheelbase_m
    out: np.ndarray = np.diff(theta, axis=-1) - 0.5 * DT_S * (rate[..., 1:] + rate[..., :-1])
    return out


def kinematics_ok(
    traj: np.ndarray, residual_limit_rad: float = RESIDUAL_LIMIT_RAD, vehicle: VehicleProfile = PAPER
) -> np.ndarray:
    """[N] True where |delta| <= delta_max, |a_lat| <= a_max_lat * 1.05 (paper: 1 rad, 4.9 * 1.05 m/s^2), v >= 0
    at every sample and the heading follows the steering (``heading_residual`` within ``residual_limit_rad`` per
    0.1 s), with ``vehicle``'s numbers."""
    return kinematic_excess(traj, residual_limit_rad, vehicle) <= 0.0


def kinematic_excess(
    traj: np.ndarray, residual_limit_rad: float = RESIDUAL_LIMIT_RAD, vehicle: VehicleProfile = PAPER
) -> np.ndarray:
    """[N] by how much a candidate breaks the kinematic limits: the largest excess over all samples of |a_lat|
    [m/s^2], plus those of |delta| [rad], of -v [m/s] and of the heading residual [rad, x 100]; <= 0 where it
    keeps them all."""
    v, delta = traj[..., V].astype(np.float64), traj[..., DELTA].astype(np.float64)
    a = np.abs(lateral_acceleration(v, np.clip(delta, -1.5, 1.5), vehicle)) - vehicle.a_max_lat_m_s2 * A_LAT_SLACK
    r = np.abs(heading_residual(traj, vehicle)) - residual_limit_rad
    out: np.ndarray = (
        np.maximum(a, 0.0).max(axis=-1)
        + np.maximum(np.abs(delta) - vehicle.delta_max_rad - 1e-6, 0.0).max(axis=-1)
        + np.maximum(-v - 1e-3, 0.0).max(axis=-1)
        + 100.0 * np.maximum(r, 0.0).max(axis=-1)
    )
    return out


def _gaps(
    traj: np.ndarray, ego: Footprint, obstacles: list[tuple[np.ndarray, Footprint]], ev: Evaluation
) -> np.ndarray:
    """[n, 31] the disc clearance [m] of candidates ``traj`` [n, 31, 5] to the nearest other vehicle at each sample
    (``footprint_clearance``); its time counts in ``ev.collision_s``."""
    started = time.perf_counter()
    tr = traj.astype(np.float64)
    x, y, theta = tr[..., X], tr[..., Y], tr[..., THETA]
    gaps = footprint_clearance(ego, x, y, theta, obstacles[0][1], obstacles[0][0])
    for pose, footprint in obstacles[1:]:
        np.minimum(gaps, footprint_clearance(ego, x, y, theta, footprint, pose), out=gaps)
    ev.collision_s += time.perf_counter() - started
    return gaps


_COARSE_CORNERS = np.arange(3, len(TIME_GRID), 3)  # every third sample after t = 0
_NOT_COARSE = np.array([k for k in range(len(TIME_GRID)) if k % 3])  # the samples a [::3] test leaves out


def _joined(coarse: Projection, rest: Projection) -> Projection:
    """[n, 31] projections from those of the samples [::3] and of the others (``_NOT_COARSE``)."""
    n = coarse.s.shape[0]
    fields = []
    for a, b in ((coarse.s, rest.s), (coarse.d, rest.d), (coarse.heading, rest.heading),
                 (coarse.segment, rest.segment)):  # fmt: skip
        out = np.empty((n, len(TIME_GRID)), dtype=a.dtype)
        out[:, ::3], out[:, _NOT_COARSE] = a, b
        fields.append(out)
    return Projection(*fields)


def obstacle_poses(scenario: Scenario, t0: float) -> Obstacles:
    """Per other vehicle: its poses [31, 3] (x, y, theta) over the horizon from ``t0`` and its footprint."""
    return [(ob.predict(t0 + TIME_GRID), ob.footprint) for ob in scenario.obstacles]


def evaluate(
    traj: np.ndarray,
    scenario: Scenario,
    t0: float,
    weights: CostWeights,
    residual_limit_rad: float = RESIDUAL_LIMIT_RAD,
) -> Evaluation:
    """Check and score candidates ``traj`` [N, 31, 5] (global frame) at scenario time ``t0``."""
    n = len(traj)
    ev = Evaluation(
        total=np.full(n, np.inf), terms={name: np.full(n, np.nan) for name in TERMS},
        rejected_by=np.full(n, -1, dtype=np.int8), clearance=np.full(n, np.inf), relaxed=np.full(n, np.inf),
    )  # fmt: skip
    kinematic = kinematics_ok(traj, residual_limit_rad, scenario.vehicle)
    ev.rejected_by[~kinematic] = 0
    started = time.perf_counter()
    obstacles = obstacle_poses(scenario, t0)  # the others' predicted poses: part of the collision check
    ev.collision_s += time.perf_counter() - started
    alive, cost = _check_and_score(traj, np.nonzero(kinematic)[0], scenario, weights, obstacles, ev)
    ev.total[alive] = cost
    if alive.size == 0:  # nothing passes: score the kinematic violators too, for the planner's fallback
        rejected = np.nonzero(~kinematic)[0]
        scratch = Evaluation(ev.total.copy(), {k: v.copy() for k, v in ev.terms.items()},
                             np.full(n, -1, dtype=np.int8), ev.clearance.copy(), ev.relaxed)  # fmt: skip
        alive, cost = _check_and_score(traj, rejected, scenario, weights, obstacles, scratch)
        excess = kinematic_excess(traj[alive], residual_limit_rad, scenario.vehicle)
        ev.relaxed[alive] = cost + FALLBACK_PENALTY * excess
        ev.clearance[rejected] = scratch.clearance[rejected]
        ev.collision_s += scratch.collision_s
        unknown = np.nonzero(np.isinf(ev.clearance))[0]
        if obstacles and unknown.size and not np.isfinite(ev.relaxed).any():
            # the planner's last resort (the largest clearance) needs every candidate's, the road's rejects too
            ev.clearance[unknown] = _gaps(traj[unknown], scenario.ego_footprint, obstacles, ev).min(axis=1)
    return ev


def _check_and_score(
    traj: np.ndarray,
    alive: np.ndarray,
    scenario: Scenario,
    weights: CostWeights,
    obstacles: Obstacles,
    ev: Evaluation,
) -> tuple[np.ndarray, np.ndarray]:
    """Road and collision checks, then the costs, of candidates ``alive``; fills ``ev`` (rejections, clearance,
    terms) and returns the survivors and their total cost.

    The road first: it rejects most candidates (~80-90 % of a CommonRoad drive's fan), and its first test costs one
    projection a candidate, so the collision check (every sample against every other vehicle) runs only on the
    candidates that stay on the road: ~4x less of it than in the other order, the same candidates kept."""
    ego = scenario.ego_footprint
    lo, hi = scenario.road
    # road, cheap first: the rear axle at the last sample must lie in the band ...
    if alive.size:
        end = scenario.reference.project(traj[alive, -1, :2])
        inside = (end.d >= lo) & (end.d <= hi)
        ev.rejected_by[alive[~inside]] = 2
        alive = alive[inside]
    # ... then the rear axle at every sample: the footprint contains the axle, so where the axle is further off
    # the band than the footprint may be at t = 0, a corner is too (exact for a straight band; for a curve of
    # radius much larger than the footprint up to a negligible second-order term) ...
    # (every third sample first: a subset of the same test, so it only saves the projections of the rejected)
    axle = None
    if alive.size:
        tr = traj[alive].astype(np.float64)
        start = scenario.reference.project(ego.corners(tr[:, :1, X], tr[:, :1, Y], tr[:, :1, THETA])).d  # [n, 1, 4]
        allowed = np.maximum(np.maximum(lo - start, start - hi).max(axis=2), 0.0) + 1e-6  # [n, 1]
        coarse = scenario.reference.project(tr[:, ::3, :2])  # [n, 11]
        inside = (np.maximum(lo - coarse.d, coarse.d - hi) <= allowed).all(axis=1)
        ev.rejected_by[alive[~inside]] = 2
        alive, tr, allowed = alive[inside], tr[inside], allowed[inside]
        # [n, 31], reused by the costs: the other 20 samples projected, the coarse ones as they are
        axle = _joined(coarse.take(inside), scenario.reference.project(tr[:, _NOT_COARSE, :2]))
        inside = (np.maximum(lo - axle.d, axle.d - hi) <= allowed).all(axis=1)
        ev.rejected_by[alive[~inside]] = 2
        alive, axle, tr, allowed = alive[inside], axle.take(inside), tr[inside], allowed[inside]
    # ... then every footprint corner at every sample (exact projection onto the reference), no further off the band
    # than at t = 0 (where ``allowed`` holds the corners' own excess, so sample 0 passes by construction): every
    # third sample first (two thirds of a drive's candidates that reach this test fail it, most of them there too),
    # then the other 20 for the rest: the same test, ~40 % fewer corners projected
    for samples in (_COARSE_CORNERS, _NOT_COARSE):
        if not alive.size:
            break
        cd = scenario.reference.project(ego.corners(tr[:, samples, X], tr[:, samples, Y], tr[:, samples, THETA])).d
        inside = (np.maximum(lo - cd, cd - hi).max(axis=2) <= allowed).all(axis=1)  # how far off the band [n, k]
        ev.rejected_by[alive[~inside]] = 2
        alive, tr, allowed = alive[inside], tr[inside], allowed[inside]
        axle = axle.take(inside) if axle is not None else None
    # collisions of the candidates on the road
    proximity = np.zeros(alive.size)
    if obstacles and alive.size:
        gaps = _gaps(traj[alive], ego, obstacles, ev)  # [n, 31]
        clear = np.asarray(~(gaps <= 0).any(axis=1))
        ev.clearance[alive] = gaps.min(axis=1)
        ev.rejected_by[alive[~clear]] = 1
        proximity = np.exp(-np.maximum(gaps, 0.0) / weights.proximity_scale_m).mean(axis=1)[clear]
        alive = alive[clear]
        axle = axle.take(clear) if axle is not None else None
    if alive.size == 0 or axle is None:
        return alive, np.zeros(0)

    tr = traj[alive].astype(np.float64)
    v_ref = scenario.reference.speed_limit(axle.s, scenario.desired_speed_m_s, scenario.curve_a_lat_m_s2)
    w = weights
    parts = {
        "velocity": w.velocity * np.mean((tr[..., V] - v_ref) ** 2, axis=1),
        "lateral": w.lateral * np.mean(axle.d**2, axis=1),
        "lateral_end": w.lateral_end * axle.d[:, -1] ** 2,
        "heading": w.heading * np.mean(wrap_angle(tr[..., THETA] - axle.heading) ** 2, axis=1),
        "proximity": w.proximity * proximity,
        "lateral_acceleration": w.lateral_acceleration
        * np.mean(lateral_acceleration(tr[..., V], tr[..., DELTA], scenario.vehicle) ** 2, axis=1),
    }
    for name, value in parts.items():
        ev.terms[name][alive] = value
    total: np.ndarray = np.sum(list(parts.values()), axis=0)
    return alive, total
