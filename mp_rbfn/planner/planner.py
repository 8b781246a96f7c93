"""The receding-horizon sampling planner, a client of the mp-rbfn service.

Each step (0.1 s): ask the service for the candidate set at the current (v0, delta0) -- a grid of end
poses around the current speed, in the model's domain, returned in the global frame (the current pose
as ``origin``) -- check and score every candidate (``mp_rbfn.planner.costs``), execute the best one for one step
(the new state is its sample at t = 0.1 s), and repeat.

With a model of the a0 variant (``initial_acceleration``) the state carries the car's acceleration: each request
sends it as a0, so every candidate starts at the acceleration the car has (a(0) = a0 exactly), and the answer's
accelerations give the next state's (the executed plan's a at t = 0.1 s). Without it every new plan starts at
whatever acceleration its own OCP chose, and each switch of plan is a step in the driven acceleration.

"The best" includes the plan being executed: its remainder (from the current sample on, continued
straight for the part of the horizon it no longer covers) is checked and scored like the new candidates,
and kept while it is feasible and no new candidate beats it by more than ``commit_margin`` (hysteresis),
for at most ``commit_steps`` steps. Without it the executed path is the chain of every new plan's first
0.1 s, which carries the model's error at t = 0.1 s into every state (see the README's planner section).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mp_rbfn.kernel.contract import DT_S, initial_acceleration_range, initial_steering_limit
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.planner.costs import RESIDUAL_LIMIT_RAD, CostWeights, Evaluation, evaluate
from mp_rbfn.planner.geometry import wrap_angle
from mp_rbfn.planner.scenarios import EgoState, Scenario
from mp_rbfn.service.clients.rest_client import Trajectories

Triple = tuple[float, float, float]
STEP_S = DT_S  # the replanning period equals the model's sample spacing: execute one sample per step
# Planner.road_ranges keeps the grid points whose end point lies within this of the road band [m]: float32 rounding
# of the served trajectories in the global frame (~1e-5 m), with room to spare.
END_MARGIN_M = 0.05
# clamp_state keeps a0 within this share of what the g-g ellipse admits at t = 0 (the domain's own test is exact)
A0_RANGE_SHARE = 0.99
SavedPlan = tuple["np.ndarray | None", int, "np.ndarray | None"]  # (plan [31, 5], age, its a(t) [31] or None)


class CandidateSource(Protocol):
    """What the planner needs of a client: ``RestClient.grid`` and ``PredictStream.grid`` both fit."""

    def grid(
        self,
        v0: float,
        delta0: float = 0.0,
        xf: Triple | None = None,
        yf: Triple | None = None,
        thetaf: Triple | None = None,
        in_domain_only: bool = True,
        model: str | None = None,
        version: int | None = None,
        origin: Triple | None = None,
        feasible_only: bool = False,
        a0: float | None = None,
        accelerations: bool = False,
    ) -> Trajectories: ...


@dataclass
class PlanStep:
    """One planning step: the request, the candidates (global frame), their evaluation and the choice."""

    t: float
    state: EgoState
    candidates: Trajectories
    evaluation: Evaluation
    chosen: int  # the best new candidate (-1: the server returned none)
    fallback: bool  # no new candidate passed the hard checks: the least-bad one is ``chosen``
    kept: bool  # the plan being executed was kept (``executed`` is its remainder), not ``chosen``
    executed: np.ndarray  # [31, 5] the trajectory whose sample at t = 0.1 s is the next state
    service_s: float  # the request's round trip (client side, decoding included)
    scoring_s: float  # checks, costs and the choice
    server_s: float = float("nan")  # of service_s, the server's own time (as its answer says; NaN: not said)
    collision_s: float = 0.0  # of scoring_s, the collision checks
    executed_a: np.ndarray | None = None  # [31] a(t) of ``executed`` [m/s^2] (None: the answer had none)


def domain_steering_limit(v: float, vehicle: VehicleProfile = PAPER) -> float:
    """The largest |delta0| the model's domain accepts at speed v (the g-g ellipse at t = 0)."""
    return float(initial_steering_limit(v, vehicle))


def clamp_state(state: EgoState, vehicle: VehicleProfile = PAPER, with_a0: bool = False) -> tuple[EgoState, bool]:
    """Keep the state inside what the model accepts: 0 <= v <= v_max, |delta| within the steering limit and
    the g-g ellipse at t = 0 (a candidate may end a step up to 5 % over it), of the model's ``vehicle``; with
    ``with_a0`` (an a0-variant model) also a within what that ellipse leaves it at (v, delta). Returns (state,
    clamped?)."""
    v = float(np.clip(state.v, 0.0, vehicle.v_max_m_s))
    limit = domain_steering_limit(v, vehicle) * (1 - 1e-4)
    delta = float(np.clip(state.delta, -limit, limit))
    a = state.a
    if with_a0:
        lo, hi = initial_acceleration_range(v, delta, vehicle)
        a = float(np.clip(a, A0_RANGE_SHARE * lo, A0_RANGE_SHARE * hi))
    clamped = v != state.v or delta != state.delta or a != state.a
    return EgoState(state.x, state.y, float(state.theta), v, delta, a), clamped


def state_after_one_step(trajectory: np.ndarray, accelerations: np.ndarray | None = None) -> EgoState:
    """The trajectory's sample at t = 0.1 s (STATE_ORDER [x, y, v, delta, theta]), with a from ``accelerations``
    [31] where known, else the central difference of v around it."""
    x, y, v, delta, theta = (float(c) for c in trajectory[1])
    if accelerations is not None:
        a = float(accelerations[1])
    else:
        a = float(trajectory[2, 2] - trajectory[0, 2]) / (2 * STEP_S)
    return EgoState(x, y, theta, v, delta, a)


def remainder(traj: np.ndarray, j: int) -> np.ndarray:
    """A plan ``traj`` [31, 5] after j executed steps, as a 3 s trajectory from now: its samples j..30, then on
    straight at the final speed with delta = 0 (every plan ends with delta = 0)."""
    index = j + np.arange(len(traj))
    out = traj[np.minimum(index, len(traj) - 1)].astype(np.float64)
    last = out[-1].copy()
    run = np.maximum(index - (len(traj) - 1), 0) * STEP_S * last[2]
    out[:, 0] += run * np.cos(last[4])
    out[:, 1] += run * np.sin(last[4])
    out[index >= len(traj) - 1, 3] = 0.0
    return out


def remainder_accelerations(a: np.ndarray | None, j: int) -> np.ndarray | None:
    """a(t) [31] of ``remainder(traj, j)``: the plan's samples j..30, then 0 (the straight run at the final speed)."""
    if a is None:
        return None
    index = j + np.arange(len(a))
    return np.where(index < len(a), a[np.minimum(index, len(a) - 1)], 0.0)


class Planner:
    """``Planner(scenario, source).step(state, t)`` -> (PlanStep, next state, clamped?).

    ``commit_margin`` [cost units] and ``commit_steps``: keep the plan being executed while it stays
    feasible and no new candidate is cheaper by more than the margin, for at most that many steps
    (``commit_margin=None``: always execute the best new candidate). ``feasible_only`` (default): the server
    drops the candidates its feasibility classifier rejects and those whose trajectory breaks the OCP's
    constraints, so only the rest travel and get scored; when it returns none, the plan being executed goes
    on (or, with none, the grid is asked for again without the filter). ``trim_to_road`` (default): ask only for
    the block of the grid whose end points can lie on the road (``road_ranges``); where that block gives nothing to
    choose from (no candidate, or none passing the road and collision checks), the whole grid is asked for, so
    every choice is the one the whole grid gives.
    """

    def __init__(
        self,
        scenario: Scenario,
        source: CandidateSource,
        weights: CostWeights | None = None,
        commit_margin: float | None = 0.1,
        commit_steps: int = 30,
        residual_limit_rad: float = RESIDUAL_LIMIT_RAD,
        feasible_only: bool = True,
        version: int | None = None,
        trim_to_road: bool = True,
        model: str | None = None,
        initial_acceleration: bool = False,
    ) -> None:
        self.trim_to_road = trim_to_road  # ask only for the lattice block whose end points can be on the road
        self.residual_limit_rad = residual_limit_rad
        self.feasible_only = feasible_only
        self.version = version  # pin a model version (None: the server's default)
        self.model = model  # the model to ask (None: the server's default); scenario.vehicle must be its profile
        self.scenario = scenario
        self.source = source
        self.weights = weights or CostWeights()
        self.commit_margin = commit_margin
        self.commit_steps = commit_steps
        # the model is of the a0 variant: send the state's a as a0 and ask for the accelerations (module docstring)
        self.initial_acceleration = initial_acceleration
        self._plan: np.ndarray | None = None  # the plan being executed (global frame) ...
        self._age = 0  # ... and how many steps of it have been executed
        self._plan_a: np.ndarray | None = None  # [31] its a(t), where the answer had it

    def save(self) -> SavedPlan:
        """The plan being executed, its age and a(t), for ``restore`` (to try a second request at the same step)."""
        return self._plan, self._age, self._plan_a

    def restore(self, saved: SavedPlan) -> None:
        self._plan, self._age, self._plan_a = saved

    def ranges(self, state: EgoState) -> tuple[Triple, Triple, Triple]:
        """The (xf, yf, thetaf) ranges for ``state`` (vehicle frame). With ``GridRanges.align`` the yf and thetaf
        lattices are shifted (by less than half a step) so that one grid point lies on the reference path,
        with its heading, at the middle of the xf range: the grid is in the vehicle frame, so otherwise no
        candidate need end on the lane centre."""
        r = self.scenario.ranges
        xf = r.xf(state.v, self.scenario.vehicle)
        if not r.align:
            return xf, r.yf, r.thetaf
        s_now = float(self.scenario.reference.project(np.array([state.x, state.y])).s)
        px, py, heading = self.scenario.reference.point_at(s_now + 0.5 * (xf[0] + xf[1]))
        c, s = np.cos(state.theta), np.sin(state.theta)
        y_rel = -s * (px - state.x) + c * (py - state.y)
        theta_rel = float(wrap_angle(heading - state.theta))
        if r.centred:
            return xf, _shifted(r.yf, y_rel), _shifted(r.thetaf, theta_rel)
        return xf, _aligned(r.yf, y_rel), _aligned(r.thetaf, theta_rel)

    def road_ranges(self, state: EgoState, xf: Triple, yf: Triple) -> tuple[Triple, Triple]:
        """The (xf, yf) ranges cut to the lattice rows and columns holding an end point on the road.

        A candidate whose end point lies off the scenario's band is rejected by the road check's first test
        (``costs``: the rear axle at the last sample), and every served trajectory ends exactly at its query's
        (xf, yf) (the models' boundary conditions; ``tests/planner/test_step_phases.py``). So the end points of the
        (xf, yf) lattice, put in the global frame of ``state`` and projected onto the reference, tell which
        candidates that test would reject before they are asked for; the ranges keep the smallest block of the
        lattice (the same points, same step) that holds every end point within ``END_MARGIN_M`` of the band. The
        points left out are only candidates the planner would reject: the choice is the same, ~half the candidates
        (and of the server's work) go. Ranges whose lattice has no such end point are kept as they are."""
        xs, ys = _lattice(xf), _lattice(yf)
        if not len(xs) or not len(ys):
            return xf, yf
        c, s = np.cos(state.theta), np.sin(state.theta)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")  # [X, Y]
        end = np.stack([state.x + c * gx - s * gy, state.y + s * gx + c * gy], axis=-1)
        d = self.scenario.reference.project(end).d
        lo, hi = self.scenario.road
        on_road = (d >= lo - END_MARGIN_M) & (d <= hi + END_MARGIN_M)
        if not on_road.any():
            return xf, yf
        rows, cols = np.nonzero(on_road.any(axis=1))[0], np.nonzero(on_road.any(axis=0))[0]
        return _cut(xf, xs, rows[0], rows[-1]), _cut(yf, ys, cols[0], cols[-1])

    def request(self, state: EgoState, feasible_only: bool | None = None, trim: bool | None = None) -> Trajectories:
        """The candidates at ``state``: the grid of ``ranges``, cut by ``road_ranges`` when ``trim`` (default: the
        planner's ``trim_to_road``)."""
        xf, yf, thetaf = self.ranges(state)
        if self.trim_to_road if trim is None else trim:
            xf, yf = self.road_ranges(state, xf, yf)
        return self._ask(state, (xf, yf, thetaf), feasible_only)

    def _ask(self, state: EgoState, ranges: tuple[Triple, Triple, Triple], feasible_only: bool | None = None
             ) -> Trajectories:  # fmt: skip
        xf, yf, thetaf = ranges
        return self.source.grid(
            v0=state.v, delta0=state.delta, xf=xf, yf=yf, thetaf=thetaf, in_domain_only=True,
            origin=(state.x, state.y, state.theta), model=self.model, version=self.version,
            feasible_only=self.feasible_only if feasible_only is None else feasible_only,
            a0=state.a if self.initial_acceleration else None, accelerations=self.initial_acceleration,
        )  # fmt: skip

    def step(self, state: EgoState, t: float) -> tuple[PlanStep, EgoState, bool]:
        started = time.perf_counter()
        full = self.ranges(state)
        cut = (*self.road_ranges(state, full[0], full[1]), full[2]) if self.trim_to_road else full
        asked = time.perf_counter()
        candidates = self._ask(state, cut)
        server_s = _server_s(candidates)
        if cut != full and len(candidates.trajectories) == 0:  # none on the road's block: the whole grid, as uncut
            cut, candidates = full, self._ask(state, full)
            server_s += _server_s(candidates)
        if len(candidates.trajectories) == 0 and self._plan is None:
            candidates = self._ask(state, full, feasible_only=False)  # nothing to go on with: take every candidate
            server_s += _server_s(candidates)
        received = time.perf_counter()
        service_s = received - asked
        evaluation = evaluate(candidates.trajectories, self.scenario, t, self.weights, self.residual_limit_rad)
        collision_s = evaluation.collision_s
        if cut != full and not evaluation.feasible.any() and not np.isfinite(evaluation.relaxed).any():
            # the last resort (_least_bad: the largest clearance) looks at every candidate: the whole grid, as uncut
            asked = time.perf_counter()
            candidates = self._ask(state, full)
            server_s += _server_s(candidates)
            service_s += time.perf_counter() - asked
            evaluation = evaluate(candidates.trajectories, self.scenario, t, self.weights, self.residual_limit_rad)
            collision_s += evaluation.collision_s
        fallback = not evaluation.feasible.any()
        kept = False
        executed_a: np.ndarray | None = None
        if len(candidates.trajectories) == 0:
            chosen, best = -1, np.inf
            assert self._plan is not None  # asked for again above
            executed = remainder(self._plan, self._age)
            executed_a = remainder_accelerations(self._plan_a, self._age)
        else:
            chosen = _least_bad(evaluation) if fallback else int(np.argmin(evaluation.total))
            executed = np.asarray(candidates.trajectories[chosen], dtype=np.float64)
            if candidates.accelerations is not None:
                executed_a = np.asarray(candidates.accelerations[chosen], dtype=np.float64)
            best = float(evaluation.total[chosen])
        if self.commit_margin is not None and self._plan is not None and self._age < self.commit_steps:
            current = remainder(self._plan, self._age)
            score = evaluate(current[None], self.scenario, t, self.weights, self.residual_limit_rad)
            collision_s += score.collision_s
            if (score.feasible[0] or chosen < 0) and (fallback or float(score.total[0]) <= best + self.commit_margin):
                kept, executed = True, current
                executed_a = remainder_accelerations(self._plan_a, self._age)
        elif chosen < 0:
            kept = True  # the plan being executed is all there is, however old
        if kept:
            self._age += 1
        else:
            self._plan, self._age, self._plan_a = executed, 1, executed_a
        done = time.perf_counter()
        step = PlanStep(t, state, candidates, evaluation, chosen, fallback, kept, executed, service_s,
                        done - started - service_s, server_s, collision_s, executed_a)  # fmt: skip
        nxt = state_after_one_step(executed, executed_a)
        nxt, clamped = clamp_state(nxt, self.scenario.vehicle, self.initial_acceleration)
        return step, nxt, clamped


def _server_s(answer: Trajectories) -> float:
    """The server's own time for ``answer`` [s] (NaN where the transport does not say)."""
    return float("nan") if answer.server_s is None else answer.server_s


def _lattice(r: Triple) -> np.ndarray:
    """The values of the range r = (min, max, step) as the server builds them (``service.core.geometry.Range``)."""
    lo, hi, step = r
    if step <= 0 or hi < lo:
        return np.zeros(0)
    return lo + step * np.arange(int(np.floor((hi - lo) / step + 1e-9)) + 1)


def _cut(r: Triple, values: np.ndarray, first: int, last: int) -> Triple:
    """The range r kept from its ``first`` to its ``last`` lattice value (the same step, so the same points)."""
    if first == 0 and last == len(values) - 1:
        return r
    return (float(values[first]), float(values[last]), r[2])


def _shifted(r: Triple, value: float) -> Triple:
    """The range r = (min, max, step) of offsets from ``value``."""
    return (value + r[0], value + r[1], r[2])


def _aligned(r: Triple, value: float) -> Triple:
    """The range r = (min, max, step) shifted by less than half a step so that ``value`` is on its lattice."""
    lo, hi, step = r
    shift = (value - lo) % step
    if shift > step / 2:
        shift -= step
    return (lo + shift, hi + shift, step)


def _least_bad(evaluation: Evaluation) -> int:
    """Nothing passed every check: of the candidates that only break the kinematic limits (they stay on the road
    and hit nobody), the one that breaks them least (``Evaluation.relaxed``), else the one with the largest
    clearance to the other vehicles."""
    if np.isfinite(evaluation.relaxed).any():
        return int(np.argmin(evaluation.relaxed))
    return int(np.argmax(evaluation.clearance))
