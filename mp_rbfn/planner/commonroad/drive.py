"""Drive a CommonRoad planning problem with the sampling planner over the service, and check the result with
CommonRoad.

``drive(path, "grpc", target, out_dir)`` -> ``DriveResult``: every time step of the scenario (``dt``), the
planner (``mp_rbfn.planner.planner.Planner``) asks the service for the candidate grid at the ego's current
(v0, delta0) over one gRPC stream (or REST), checks and scores the candidates against the road band and the
other vehicles' trajectories as the scenario gives them, and the ego (CommonRoad's KS model,
``vehicle.py``) tracks the best plan for one step. After each step the planning problem's goal test (in the
CommonRoad worker) says whether the goal is reached; the drive stops there or at the end of the goal's time
window. Then the worker checks the driven trajectory: collisions with CommonRoad's drivability checker, the
goal test, and the written CommonRoad solution (KS, BMW 320i) with the solution / feasibility checker.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import DT_S, TIME_GRID
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile, commonroad_vehicle_type
from mp_rbfn.planner.commonroad.bridge import CommonRoadWorker
from mp_rbfn.planner.commonroad.problem import (
    FAR_AWAY_M,
    DriveProblem,
    from_worker,
    grid_ranges_for,
    local_reference,
    rectangle_of,
)
from mp_rbfn.planner.commonroad.vehicle import simulate, track
from mp_rbfn.planner.costs import CostWeights
from mp_rbfn.planner.demo import FAN_SAMPLE, _fan_sample, model_interface, motion_line, open_source
from mp_rbfn.planner.geometry import rectangle_distance
from mp_rbfn.planner.motion import MotionFigures, motion_figures
from mp_rbfn.planner.planner import Planner, PlanStep, clamp_state, state_after_one_step
from mp_rbfn.planner.scenarios import EgoState
from mp_rbfn.planner.timing import StepTimes, phase_lines

# The heading check of the candidates (costs.heading_residual) per 0.1 s. The demo (0.01 rad) executes the plans'
# samples themselves; here the ego is the KS model tracking the plan's steering angle and speed, so the driven
# path is KS-consistent whatever the plan's heading does, and the check only has to keep out plainly wrong
# candidates (model extrapolation: 0.01-0.04 rad and more).
DRIVE_RESIDUAL_LIMIT_RAD = 0.03
APPROACH_DECEL_M_S2 = 1.5  # braking towards a turn ahead [m/s^2]: gentle, well inside the g-g limit
APPROACH_AHEAD_M = 60.0  # how far ahead the path is searched for turns [m]


@dataclass
class DriveResult:
    """A drive: the KS states (rear axle ``[x, y, delta, v, theta]``) at each time step, the plan executed at
    each step, a sample of each step's candidates, latencies, and CommonRoad's verdict (``check``)."""

    problem: DriveProblem
    transport: str
    times: np.ndarray  # [K+1] s from the initial time step
    ks: np.ndarray  # [K+1, 5] rear-axle KS states
    plans: np.ndarray  # [K, 31, 5] the plan tracked at each step (STATE_ORDER, global frame, rear axle)
    fans: np.ndarray  # [K, FAN_SAMPLE, 31, 2]
    fan_feasible: np.ndarray  # [K, FAN_SAMPLE]
    n_candidates: np.ndarray  # [K]
    n_feasible: np.ndarray  # [K]
    service_s: np.ndarray  # [K] request round trips
    scoring_s: np.ndarray  # [K] checks, costs and the choice
    fallback_steps: int  # steps whose tracked plan did not pass every check
    brake_steps: int  # steps at which no candidate stayed on the road clear of the others: braking_plan
    retry_steps: int  # steps that asked a second time, from the steering angle nearest 0 (a fallback at the first)
    stopped: str  # why the drive ended: "goal reached", "time window over", "step limit"
    check: dict[str, Any] = field(default_factory=dict)  # the worker's check answer
    step_times: StepTimes = field(default_factory=StepTimes)  # where each step's time went (planner.timing)
    min_distance_m: float | None = None
    model: str = ""
    version: int = 0
    initial_acceleration: bool = False  # the planner carried the car's acceleration as a0 (an a0-variant model)

    @property
    def steps(self) -> int:
        return len(self.service_s)

    def cg_states(self) -> np.ndarray:
        """[K+1, 6] rows (time step, x, y, delta, v, theta) with CommonRoad's position (centre of gravity)."""
        cx, cy = self.problem.centre(self.ks[:, 0], self.ks[:, 1], self.ks[:, 4])
        step = self.problem.initial_step + np.arange(len(self.ks))
        return np.column_stack([step, cx, cy, self.ks[:, 2], self.ks[:, 3], self.ks[:, 4]])

    def latency_ms(self) -> dict[str, float]:
        total = (self.service_s + self.scoring_s) * 1e3
        if not len(total):
            return {"p50": math.nan, "p99": math.nan}
        return {"p50": float(np.percentile(total, 50)), "p99": float(np.percentile(total, 99))}

    def spec_summary(self) -> dict[str, Any]:
        """The object of SPEC's ``mp-rbfn drive --json``."""
        return {
            "scenario": self.problem.scenario_id,
            "goal_reached": bool(self.check.get("goal_reached", False)),
            "collision_free": bool(self.check.get("collision_free", False)),
            "solution_valid": bool(self.check.get("solution_valid", False)),
            "min_distance_m": self.min_distance_m,
            "steps": self.steps,
            "step_latency_ms": self.latency_ms(),
            "step_phases_ms": self.step_times.summary_ms(),
            # the driven longitudinal motion of the written states (planner.motion; issue 25)
            **{k: v for k, v in self.motion().as_json().items() if k != "max_lat_accel_m_s2"},
            "initial_acceleration": self.initial_acceleration,
        }

    def motion(self) -> MotionFigures:
        """What the driven states do to the occupants (finite differences of v, as a solution's reader sees it)."""
        return motion_figures(self.ks[:, 3], self.ks[:, 2], self.problem.dt, self.problem.vehicle.wheelbase_m)

    @property
    def ok(self) -> bool:
        s = self.spec_summary()
        return bool(s["goal_reached"] and s["collision_free"] and s["solution_valid"])

    def details(self) -> dict[str, Any]:
        """The SPEC summary and more (written next to the solution as ``drive.json``)."""
        final = self.cg_states()[-1]
        return {
            **self.spec_summary(),
            "transport": self.transport,
            "model": self.model,
            "version": self.version,
            "stopped": self.stopped,
            "duration_s": float(self.times[-1]),
            "route": list(self.problem.route),
            "solution": self.check.get("solution_path"),
            "solution_check": self.check.get("solution_reason"),
            "commonroad_io": self.check.get("commonroad_io"),
            "drivability_checker": self.check.get("drivability_checker"),
            "final_state": dict(zip(("step", "x", "y", "delta", "v", "theta"), map(float, final), strict=True)),
            "service_ms_p50": float(np.percentile(self.service_s, 50) * 1e3) if self.steps else math.nan,
            "scoring_ms_p50": float(np.percentile(self.scoring_s, 50) * 1e3) if self.steps else math.nan,
            "candidates_median": float(np.median(self.n_candidates)) if self.steps else 0.0,
            "fallback_steps": self.fallback_steps,
            "retry_steps": self.retry_steps,
            "brake_steps": self.brake_steps,
        }

    def summary_lines(self) -> list[str]:
        s = self.details()
        yes = {True: "yes", False: "NO"}
        dist = "n/a (no other vehicle)" if s["min_distance_m"] is None else f"{s['min_distance_m']:.2f} m"
        lat = s["step_latency_ms"]
        return [
            f"scenario {s['scenario']} over {s['steps']} steps ({s['duration_s']:.1f} s, stopped: {s['stopped']}), "
            f"model {self.model} v{self.version}, transport {self.transport}",
            f"goal reached: {yes[s['goal_reached']]}; collision-free (drivability checker): "
            f"{yes[s['collision_free']]}; solution valid: {yes[s['solution_valid']]} ({s['solution_check']})",
            f"min distance to the other vehicles (rectangle to rectangle): {dist}",
            motion_line(s),
            f"step latency p50 / p99: {lat['p50']:.1f} / {lat['p99']:.1f} ms (service p50 {s['service_ms_p50']:.1f} "
            f"ms, scoring p50 {s['scoring_ms_p50']:.1f} ms; median {s['candidates_median']:.0f} candidates)",
            *phase_lines(s["step_phases_ms"]),
            f"solution: {s['solution']}",
        ]


def load(
    path: str | Path, worker: CommonRoadWorker, vehicle: VehicleProfile = PAPER, vehicle_type: int = 2
) -> DriveProblem:
    """Read the scenario and its planning problem (in the worker) into a DriveProblem."""
    return from_worker(worker.call("load", path=str(Path(path).resolve()), vehicle_type=vehicle_type), vehicle)


def min_distance(problem: DriveProblem, ks: np.ndarray, times: np.ndarray) -> float | None:
    """Smallest exact rectangle-to-rectangle distance [m] between the ego and any other vehicle present at the
    same time step (None: there is no other vehicle)."""
    sc = problem.scenario
    if not sc.obstacles:
        return None
    mine = sc.ego_footprint.corners(ks[:, 0], ks[:, 1], ks[:, 4])
    best = math.inf
    for ob in sc.obstacles:
        pose = ob.predict(times)
        present = pose[:, 0] < FAR_AWAY_M / 2
        if present.any():
            theirs = rectangle_of(ob).corners(pose[:, 0], pose[:, 1], pose[:, 2])
            best = min(best, float(rectangle_distance(mine[present], theirs[present]).min()))
    return best if math.isfinite(best) else None


def drive(
    path: str | Path,
    transport: str,
    target: str,
    out_dir: Path,
    worker: CommonRoadWorker,
    weights: CostWeights | None = None,
    max_steps: int | None = None,
    commit_margin: float | None = 0.1,
    seed: int = 0,
    residual_limit_rad: float = DRIVE_RESIDUAL_LIMIT_RAD,
    progress: Callable[[str, int, int, float], None] | None = None,
    model: str | None = None,
) -> DriveResult:
    """Drive the scenario at ``path`` against the server at ``target`` (``transport`` grpc: HOST:PORT, rest: a
    URL) with ``model`` (None: the server's default) and check the result; the solution is written to
    ``out_dir``. The ego is the CommonRoad vehicle of the model's profile (``commonroad_vehicle_type``): its
    rectangle for the collision checks, its KS model and bounds for the simulation and the solution.
    ``progress(phase, step, steps, v)``: after each step ("step": steps done, the most there can be, the ego's
    speed [m/s]) and before CommonRoad's checks ("check")."""
    interface = model_interface(transport, target, model)
    vehicle = interface.vehicle
    problem = load(path, worker, vehicle, commonroad_vehicle_type(vehicle))
    dt = problem.dt
    if abs(dt - DT_S) > 1e-9:  # a plan's remainder is kept only when a step is one sample of the model
        commit_margin = None
    base = problem.scenario
    limit = math.ceil(problem.t_end / dt - 1e-9)
    stopped = "time window over"
    if max_steps is not None and max_steps < limit:
        limit, stopped = max_steps, "step limit"
    rng = np.random.default_rng(seed)
    start = problem.start
    x = np.array([start.x, start.y, start.delta, start.v, start.theta])
    a_now = start.a  # m/s^2: the car's acceleration, carried from plan to plan (the a0 of an a0-variant model)
    ks, plans, fans, fan_ok = [x], [], [], []
    n_cand, n_feas, service_s, scoring_s = [], [], [], []
    fallback, retries, braked, served, version = 0, 0, 0, "", 0
    step_times = StepTimes()
    if _goal(worker, problem, x, 0):
        stopped = "goal reached"
        limit = 0
    with open_source(transport, target) as source:
        planner = Planner(
            base, source, weights, commit_margin=commit_margin, residual_limit_rad=residual_limit_rad, model=model,
            initial_acceleration=interface.initial_acceleration,
        )  # fmt: skip
        for k in range(limit):
            started = time.perf_counter()
            t = k * dt
            state = EgoState(float(x[0]), float(x[1]), float(x[4]), float(x[3]), float(x[2]), a_now)
            s_now = float(base.reference.project(np.array([state.x, state.y])).s)
            local = replace(base, reference=local_reference(base.reference, s_now, state.v))
            # slow down for a sharp turn before it enters the 3 s horizon (APPROACH_DECEL_M_S2, APPROACH_AHEAD_M)
            approach = base.reference.approach_speed(
                s_now, problem.desired_speed(t, s_now), base.curve_a_lat_m_s2, APPROACH_DECEL_M_S2, APPROACH_AHEAD_M
            )
            planner.scenario = replace(
                local, desired_speed_m_s=approach, ranges=grid_ranges_for(local, state, base.ranges)
            )
            request, _ = clamp_state(state, vehicle, interface.initial_acceleration)
            saved = planner.save()
            step, _, _ = planner.step(request, t)
            retried = False
            reach = problem.vehicle.steering_rate_max_rad_s * dt
            delta = float(np.sign(request.delta) * max(abs(request.delta) - reach, 0.0))
            if step.fallback and delta != request.delta:
                # no new candidate passed the checks: ask again from the steering angle nearest 0 that the car
                # reaches within this step (where the model's data hold most plans; docs/commonroad.md) and take
                # those candidates if one passes
                first = planner.save()
                planner.restore(saved)
                again, _, _ = planner.step(replace(request, delta=delta), t)
                retried = True
                if again.fallback:
                    planner.restore(first)
                    _add_times(step, again)
                else:
                    _add_times(again, step)
                    step = again
            retries += retried
            plan, plan_a = step.executed, step.executed_a
            if step.fallback and not step.kept and not np.isfinite(step.evaluation.relaxed).any():
                # every candidate hits someone or leaves the road: brake along the current path instead
                plan = braking_plan(x, problem.vehicle.wheelbase_m)
                plan_a = braking_accelerations(plan)
                planner.restore((plan, 1, plan_a))  # the plan being executed now: it may be kept while it stays clear
                braked += 1
            a_now = state_after_one_step(plan, plan_a).a  # the plan's a at t = 0.1 s: the next request's a0
            x = simulate(x, track(x, plan, TIME_GRID, dt, problem.vehicle), dt, problem.vehicle)
            ks.append(x)
            plans.append(plan)
            traj, feasible = step.candidates.trajectories, step.evaluation.feasible
            pick = _fan_sample(rng, feasible)
            fan = np.full((FAN_SAMPLE, traj.shape[1], 2), np.nan)
            fan[: len(pick)] = traj[pick, :, :2]
            ok = np.zeros(FAN_SAMPLE, dtype=bool)
            ok[: len(pick)] = feasible[pick]
            fans.append(fan)
            fan_ok.append(ok)
            n_cand.append(len(traj))
            n_feas.append(int(feasible.sum()))
            service_s.append(step.service_s)
            scoring_s.append(step.scoring_s)
            fallback += step.fallback
            served, version = step.candidates.model, step.candidates.version
            if progress is not None:
                progress("step", k + 1, limit, float(x[3]))
            asked = time.perf_counter()
            reached = _goal(worker, problem, x, k + 1)
            done = time.perf_counter()
            step_times.add(step.service_s, step.server_s, step.scoring_s, step.collision_s, done - asked,
                           done - started)  # fmt: skip
            if reached:
                stopped = "goal reached"
                break
    ks_arr = np.array(ks)
    times = dt * np.arange(len(ks_arr))
    result = DriveResult(
        problem=problem, transport=transport, times=times, ks=ks_arr,
        plans=np.array(plans) if plans else np.zeros((0, len(TIME_GRID), 5)),
        fans=np.array(fans) if fans else np.zeros((0, FAN_SAMPLE, len(TIME_GRID), 2)),
        fan_feasible=np.array(fan_ok) if fan_ok else np.zeros((0, FAN_SAMPLE), dtype=bool),
        n_candidates=np.array(n_cand), n_feasible=np.array(n_feas), service_s=np.array(service_s),
        scoring_s=np.array(scoring_s), fallback_steps=fallback, retry_steps=retries, brake_steps=braked,
        stopped=stopped, model=served, version=version, step_times=step_times,
        initial_acceleration=interface.initial_acceleration,
    )  # fmt: skip
    result.min_distance_m = min_distance(problem, ks_arr, times)
    if progress is not None:
        progress("check", len(plans), limit, float(ks_arr[-1, 3]))
    result.check = worker.call("check", states=result.cg_states().tolist(), out_dir=str(Path(out_dir).resolve()))
    return result


BRAKE_M_S2 = 4.0  # deceleration of braking_plan [m/s^2]


def braking_plan(x: np.ndarray, wheelbase_m: float) -> np.ndarray:
    """From KS state ``x`` (rear axle ``[x, y, delta, v, theta]``) of a car of ``wheelbase_m``: brake at BRAKE_M_S2
    to a stop, steering held,
    as a plan [31, 5] in STATE_ORDER on TIME_GRID (the fallback when every candidate is rejected by the
    collision or the road check: standing still beats swerving into the unknown)."""
    t = TIME_GRID
    v0, delta, theta0 = float(x[3]), float(x[2]), float(x[4])
    t_stop = v0 / BRAKE_M_S2
    tc = np.minimum(t, t_stop)
    v = v0 - BRAKE_M_S2 * tc
    s = v0 * tc - 0.5 * BRAKE_M_S2 * tc**2
    # heading along the arc of the held steering angle (curvature tan(delta) / L, L of the driven vehicle)
    kappa = np.tan(delta) / wheelbase_m
    theta = theta0 + kappa * s
    if abs(kappa) > 1e-9:
        px = x[0] + (np.sin(theta) - np.sin(theta0)) / kappa
        py = x[1] - (np.cos(theta) - np.cos(theta0)) / kappa
    else:
        px, py = x[0] + s * np.cos(theta0), x[1] + s * np.sin(theta0)
    return np.stack([px, py, v, np.full_like(t, delta), theta], axis=1)


def braking_accelerations(plan: np.ndarray) -> np.ndarray:
    """a(t) [31] of a ``braking_plan``: -BRAKE_M_S2 while it still moves, 0 once stopped."""
    return np.where(plan[:, 2] > 0.0, -BRAKE_M_S2, 0.0)


def _add_times(step: PlanStep, other: PlanStep) -> None:
    """Count ``other``'s request and scoring (a second request at the same step) in ``step``'s times."""
    step.service_s += other.service_s
    step.scoring_s += other.scoring_s
    step.server_s += other.server_s
    step.collision_s += other.collision_s


def _goal(worker: CommonRoadWorker, problem: DriveProblem, x: np.ndarray, k: int) -> bool:
    """The planning problem's goal test of KS state ``x`` (rear axle) at step ``k`` after the initial one."""
    cx, cy = problem.centre(x[0], x[1], x[4])
    row = [problem.initial_step + k, float(cx), float(cy), float(x[4]), float(x[3])]
    return bool(worker.call("goal", states=[row])[0])
