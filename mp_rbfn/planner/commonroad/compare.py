"""``mp-rbfn compare``: MP-RBFN's planner and CommonRoad's reactive planner on the same planning problems, judged
by one evaluator.

Each scenario is driven by
- ``mp-rbfn``: ``mp-rbfn drive`` as it is (``drive.drive``: the sampling planner over the service, the ego as
  CommonRoad's KS model tracking the plan), and
- ``reactive`` / ``reactive-tuned``: CommonRoad's reactive planner (``commonroad-reactive-planner``, Frenet
  sampling of quintic / quartic polynomials) with its defaults / with the tuned configuration its repository ships
  for the scenario's map (``REACTIVE_TUNED``), in the CommonRoad environment (``reactive_worker.py``), replanning
  every ``replanning_frequency`` steps and following its plan in between, as the planner's own loop does.

Then every drive goes through the same ``evaluate``: the CommonRoad worker's ``check`` (the planning problem's
goal test, collisions of each ego rectangle with the drivability checker, the states written as a KS solution of
the BMW 320i and given to ``valid_solution``), the exact rectangle-to-rectangle minimum distance to the other
vehicles (``drive.min_distance``), and the motion figures of the written states (``motion_figures``): max and RMS
longitudinal jerk and max |a| from the speeds, max lateral acceleration ``v^2 tan(delta) / l`` (the KS model's,
``l`` the wheelbase), time to goal, planning time per call and per 0.1 s driven.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.planner.commonroad import drive as cr_drive
from mp_rbfn.planner.commonroad.bridge import CommonRoadError, CommonRoadWorker, commonroad_python
from mp_rbfn.planner.commonroad.problem import DriveProblem
from mp_rbfn.planner.motion import motion_figures

REACTIVE_WORKER = Path(__file__).with_name("reactive_worker.py")
# Ours over the service, each named by the model it asks (mp-rbfn-a0: the a0 variant, the planner carrying the car's
# acceleration), and CommonRoad's reactive planner with its defaults and its repository's tuned configuration.
OUR_PLANNERS = ("mp-rbfn", "mp-rbfn-a0")
PLANNERS = (*OUR_PLANNERS, "reactive", "reactive-tuned")
REACTIVE_TIMEOUT_S = 1800.0  # one reactive drive; the defaults take ~0.5-7 s a call on 2 loaded cores
PER_S = 0.1  # planning time is also given per this much driving [s]

# The tuned configurations that commonroad-reactive-planner's repository ships (release 2024.1, folder
# configurations/), by the scenario's map (the scenario id up to its first '-'): only the keys they set; every
# other value is the planner's default. Their debug sections (no plots, multiproc with 6 workers) change nothing
# against the defaults.
REACTIVE_TUNED: dict[str, tuple[str, dict[str, dict[str, Any]]]] = {
    "ZAM_Over": (
        "configurations/ZAM_Over-1_1.yaml",
        {"planning": {"dt": 0.1, "replanning_frequency": 3, "time_steps_computation": 20},
         "sampling": {"t_min": 0.2}, "vehicle": {"id_type_vehicle": 2}},
    ),
    "ZAM_Tjunction": (
        "configurations/ZAM_Tjunction-1_42_T-1.yaml",
        {"planning": {"dt": 0.1, "replanning_frequency": 3, "time_steps_computation": 20,
                      "low_vel_mode_threshold": 2.0},
         "sampling": {"t_min": 1.0}, "vehicle": {"id_type_vehicle": 2}},
    ),
}  # fmt: skip


def tuned_config(scenario_id: str) -> tuple[str, dict[str, dict[str, Any]]] | None:
    """The repository's tuned reactive-planner configuration for this scenario's map (its file name and the
    sections it sets), or None where the repository ships none."""
    return REACTIVE_TUNED.get(scenario_id.split("-", 1)[0])


@dataclass
class Evaluation:
    """One planner's drive of one scenario, as the evaluator sees it (``--json`` prints ``as_json()``)."""

    scenario: str
    planner: str  # one of PLANNERS
    config: str  # which configuration, in words
    goal_reached: bool
    collision_free: bool
    solution_valid: bool
    solution_check: str  # the solution checker's verdict, or the first test it failed
    min_distance_m: float | None  # None: no other vehicle
    max_jerk_m_s3: float
    rms_jerk_m_s3: float
    max_abs_accel_m_s2: float
    max_lat_accel_m_s2: float
    time_to_goal_s: float | None  # None: the goal was not reached
    steps: int  # time steps driven
    calls: int  # planning calls
    planning_ms_per_call: dict[str, float]  # p50, p99, mean over the calls
    planning_ms_per_0_1s: float  # all planning time / (time driven / 0.1 s)
    stopped: str  # why the drive ended
    solution: str | None = None  # the written CommonRoad solution
    extra: dict[str, Any] = field(default_factory=dict)  # planner-specific: model version, the reactive config

    def as_json(self) -> dict[str, Any]:
        from mp_rbfn.planner.commonroad.cli import _finite

        return dict(_finite(asdict(self)))


def evaluate(
    problem: DriveProblem,
    ks: np.ndarray,
    check: dict[str, Any],
    call_s: Sequence[float],
    *,
    planner: str,
    config: str,
    stopped: str,
    extra: dict[str, Any] | None = None,
) -> Evaluation:
    """The evaluator of every planner: ``ks`` [K+1, 5] driven rear-axle KS states ``[x, y, delta, v, theta]`` at
    the scenario's steps from its initial one, ``check`` the CommonRoad worker's verdict on them (``check_states``),
    ``call_s`` the wall time of each planning call [s]."""
    ks = np.asarray(ks, dtype=np.float64)
    dt = problem.dt
    times = dt * np.arange(len(ks))
    motion = motion_figures(ks[:, 3], ks[:, 2], dt, problem.vehicle.wheelbase_m)
    calls = np.asarray(call_s, dtype=np.float64) * 1e3
    driven_s = float(times[-1])
    goal = bool(check.get("goal_reached", False))
    return Evaluation(
        scenario=problem.scenario_id, planner=planner, config=config, goal_reached=goal,
        collision_free=bool(check.get("collision_free", False)),
        solution_valid=bool(check.get("solution_valid", False)), solution_check=str(check.get("solution_reason", "")),
        min_distance_m=cr_drive.min_distance(problem, ks, times),
        max_jerk_m_s3=motion.max_jerk_m_s3, rms_jerk_m_s3=motion.rms_jerk_m_s3,
        max_abs_accel_m_s2=motion.max_abs_accel_m_s2, max_lat_accel_m_s2=motion.max_lat_accel_m_s2,
        time_to_goal_s=float(check.get("goal_state_index", 0)) * dt if goal else None,
        steps=len(ks) - 1, calls=len(calls),
        planning_ms_per_call={
            "p50": float(np.percentile(calls, 50)) if len(calls) else math.nan,
            "p99": float(np.percentile(calls, 99)) if len(calls) else math.nan,
            "mean": float(calls.mean()) if len(calls) else math.nan,
        },
        planning_ms_per_0_1s=float(calls.sum() / (driven_s / PER_S)) if driven_s > 0 else math.nan,
        stopped=stopped, solution=check.get("solution_path"), extra=dict(extra or {}),
    )  # fmt: skip


def check_states(worker: CommonRoadWorker, problem: DriveProblem, ks: np.ndarray, out_dir: Path) -> dict[str, Any]:
    """The CommonRoad worker's ``check`` of rear-axle KS states ``ks`` [K+1, 5] (the solution goes to ``out_dir``)."""
    cx, cy = problem.centre(ks[:, 0], ks[:, 1], ks[:, 4])
    step = problem.initial_step + np.arange(len(ks))
    rows = np.column_stack([step, cx, cy, ks[:, 2], ks[:, 3], ks[:, 4]])
    result: dict[str, Any] = worker.call("check", states=rows.tolist(), out_dir=str(Path(out_dir).resolve()))
    return result


@dataclass
class ReactiveDrive:
    """The reactive worker's answer: rear-axle states ``[step, x, y, delta, v, theta, a]`` and its calls."""

    states: np.ndarray  # [K+1, 7]
    call_s: list[float]
    stopped: str
    config: dict[str, Any]
    version: str
    wall_s: float  # the whole worker run, start-up included


def run_reactive(
    path: str | Path,
    sections: dict[str, dict[str, Any]],
    python: str | Path | None = None,
    max_steps: int | None = None,
    timeout_s: float = REACTIVE_TIMEOUT_S,
) -> ReactiveDrive:
    """Drive the scenario at ``path`` with the reactive planner (``sections`` over its defaults) in the CommonRoad
    environment; raises CommonRoadError with the worker's one-line error."""
    interpreter = commonroad_python(python)
    request = {"path": str(Path(path).resolve()), "config": sections, "max_steps": max_steps}
    t0 = time.perf_counter()
    # its own session: on a timeout the planner's checking processes go with it
    proc = subprocess.Popen(
        [str(interpreter), "-I", str(REACTIVE_WORKER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        out, err = proc.communicate(json.dumps(request), timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise CommonRoadError(f"the reactive planner did not finish {path} within {timeout_s:.0f} s") from None
    wall = time.perf_counter() - t0
    line = out.strip().splitlines()[-1] if out.strip() else ""
    if not line:
        tail = err.strip().splitlines()
        last = f": {tail[-1]}" if tail else ""
        raise CommonRoadError(f"the reactive planner worker exited ({proc.returncode}){last}")
    answer = json.loads(line)
    if not answer.get("ok"):
        error = str(answer.get("error", "unknown error"))
        if "commonroad_rp" in error:
            error += f" ({interpreter} lacks the reactive planner: run scripts/setup-commonroad.sh)"
        raise CommonRoadError(f"reactive planner on {path}: {error}")
    r = answer["result"]
    return ReactiveDrive(
        states=np.asarray(r["states"], dtype=np.float64), call_s=[float(x) for x in r["call_s"]],
        stopped=str(r["stopped"]), config=r["config"], version=str(r["commonroad_reactive_planner"]), wall_s=wall,
    )  # fmt: skip


def compare(
    path: str | Path,
    planners: Sequence[str],
    transport: str,
    target: str,
    out_dir: Path,
    worker: CommonRoadWorker,
    python: str | Path | None = None,
    max_steps: int | None = None,
) -> list[Evaluation]:
    """Drive the scenario at ``path`` with each of ``planners`` (PLANNERS; a ``reactive-tuned`` without a tuned
    configuration for this map is left out) and evaluate each drive; solutions go to ``out_dir/<planner>/``."""
    problem = cr_drive.load(path, worker)
    out: list[Evaluation] = []
    for name in planners:
        if name in OUR_PLANNERS:
            result = cr_drive.drive(path, transport, target, out_dir / name, worker, max_steps=max_steps, model=name)
            out.append(
                evaluate(
                    problem, result.ks, result.check, list(result.service_s + result.scoring_s), planner=name,
                    config=f"mp-rbfn drive defaults, model {result.model} v{result.version} over {transport}",
                    stopped=result.stopped, extra={"model": result.model, "version": result.version,
                                                   "initial_acceleration": result.initial_acceleration},
                )
            )  # fmt: skip
            continue
        if name == "reactive":
            sections: dict[str, dict[str, Any]] = {}
            config = "commonroad-reactive-planner defaults"
        elif name == "reactive-tuned":
            tuned = tuned_config(problem.scenario_id)
            if tuned is None:
                continue
            config = f"commonroad-reactive-planner, its repository's {tuned[0]}"
            sections = tuned[1]
        else:
            raise ValueError(f"unknown planner {name!r} (one of {', '.join(PLANNERS)})")
        run = run_reactive(path, sections, python, max_steps=max_steps)
        if abs(float(run.config["planning"]["dt"]) - problem.dt) > 1e-9:
            raise CommonRoadError(f"the reactive planner's dt {run.config['planning']['dt']} s is not the scenario's")
        ks = run.states[:, [1, 2, 3, 4, 5]]  # rear axle [x, y, delta, v, theta], as the planner keeps its states
        check = check_states(worker, problem, ks, out_dir / name)
        extra = {"reactive_planner": run.version, "reactive_config": run.config, "worker_wall_s": run.wall_s}
        out.append(evaluate(problem, ks, check, run.call_s, planner=name, config=config, stopped=run.stopped,
                            extra=extra))  # fmt: skip
    return out


TABLE_HEAD = (
    "| scenario | planner | goal / collision-free / valid | min distance | max / RMS jerk [m/s^3] | max abs a [m/s^2] "
    "| max lat. a [m/s^2] | time to goal | planning p50 a call (calls) | planning per 0.1 s driven |\n"
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
)


def table_row(e: Evaluation) -> str:
    """One markdown row of TABLE_HEAD."""
    yes = {True: "yes", False: "**no**"}
    dist = "n/a" if e.min_distance_m is None else f"{e.min_distance_m:.2f} m"
    goal = "-" if e.time_to_goal_s is None else f"{e.time_to_goal_s:.1f} s"
    return (
        f"| `{e.scenario}` | {e.planner} | {yes[e.goal_reached]} / {yes[e.collision_free]} / {yes[e.solution_valid]} "
        f"| {dist} | {e.max_jerk_m_s3:.1f} / {e.rms_jerk_m_s3:.1f} | {e.max_abs_accel_m_s2:.2f} "
        f"| {e.max_lat_accel_m_s2:.2f} | {goal} | {e.planning_ms_per_call['p50']:.0f} ms ({e.calls}) "
        f"| {e.planning_ms_per_0_1s:.0f} ms |"
    )
