"""CommonRoad's reactive planner (PyPI ``commonroad-reactive-planner``, a Frenet sampling planner of quintic and
quartic polynomials) driving one planning problem: the baseline of ``mp-rbfn compare``.

It runs in the CommonRoad environment (``scripts/setup-commonroad.sh`` installs the planner there), never in the
project's, as a script in isolated mode (``python -I reactive_worker.py``), so it imports nothing of ``mp_rbfn``.
One request on stdin, one answer on stdout, each one JSON object:

- request ``{"path": SCENARIO.xml, "config": {"planning": {..}, "sampling": {..}, "debug": {..}, "vehicle": {..}},
  "max_steps": N | null}``: the sections override the planner's own defaults (``ReactivePlannerConfiguration``);
  ``{}`` is its defaults; ``max_steps`` stops the drive after that many time steps;
- answer ``{"ok": true, "result": {...}}``: the driven states ``[step, x, y, delta, v, theta, a]`` (rear axle, as
  the planner keeps them; m, rad, m/s, m/s^2), the wall time of each ``plan()`` call [s] and the step it planned
  from, why the drive stopped, and the configuration that was in force; or ``{"ok": false, "error": "one line"}``.

The loop is the one the planner's own ``run_planner.py`` (release 2024.1) describes, written here against release
2025.1: the reference path and curvilinear coordinate system from the package's ``create_initial_ref_path`` /
``create_coordinate_system``; every ``replanning_frequency`` steps a new plan, in between the ego follows the last
plan's states; the drive ends at the first state that passes the planning problem's goal test, at the end of the
goal's time window, or when the planner finds no trajectory. ``plan()`` returns three items in 2025.1 (the
Cartesian trajectory, the longitudinal and the lateral curvilinear states). commonroad-clcs 2025.x raises where
the planner expects None for a point outside the projection domain; with ``debug.multiproc`` (the default) that
exception ends a checking process before it answers and the planner waits for it forever, so the coordinate
system here answers None there, as the planner expects.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
import traceback
from typing import Any


def _tolerant(cs: Any) -> Any:
    """``cs`` (the planner's CoordinateSystem) as one whose ``convert_to_cartesian_coords`` answers None outside the
    projection domain instead of raising (what the planner's kinematic check expects)."""
    from commonroad_clcs.pycrccosy import (
        CurvilinearProjectionDomainLateralError,
        CurvilinearProjectionDomainLongitudinalError,
    )
    from commonroad_rp.utility.utils_coordinate_system import CoordinateSystem

    outside = (CurvilinearProjectionDomainLateralError, CurvilinearProjectionDomainLongitudinalError, ValueError)

    class TolerantCoordinateSystem(CoordinateSystem):  # type: ignore[misc]
        def convert_to_cartesian_coords(self, s: float, d: float) -> Any:
            try:
                return super().convert_to_cartesian_coords(s, d)
            except outside:  # (s, d) outside the projection domain
                return None

    copy = TolerantCoordinateSystem.__new__(TolerantCoordinateSystem)
    copy.__setstate__(cs.__getstate__())  # the same C++ object state and precomputed reference (its pickle state)
    return copy


def _config(scenario: Any, problem: Any, problems: Any, sections: dict[str, dict[str, Any]]) -> Any:
    from commonroad_rp.utility.config import (
        DebugConfiguration,
        PlanningConfiguration,
        ReactivePlannerConfiguration,
        SamplingConfiguration,
        VehicleConfiguration,
    )

    unknown = set(sections) - {"planning", "sampling", "debug", "vehicle"}
    if unknown:
        raise ValueError(f"unknown configuration sections {sorted(unknown)}")
    config = ReactivePlannerConfiguration(
        planning=PlanningConfiguration(**sections.get("planning", {})),
        sampling=SamplingConfiguration(**sections.get("sampling", {})),
        debug=DebugConfiguration(**sections.get("debug", {})),
        vehicle=VehicleConfiguration(**sections.get("vehicle", {})),
    )
    # the vehicle's parameters not given come from its CommonRoad vehicle type (2: BMW 320i), as the planner's
    # own ReactivePlannerConfiguration.load does
    config.vehicle.update_vehicle_config(sections.get("vehicle", {}))
    config.update(scenario=scenario, planning_problem=problem)
    config.planning_problem_set = problems
    return config


def _public(section: Any) -> dict[str, Any]:
    return {k: v for k, v in dataclasses.asdict(section).items() if not k.startswith("_")}


def _row(state: Any) -> list[float]:
    return [int(state.time_step), float(state.position[0]), float(state.position[1]), float(state.steering_angle),
            float(state.velocity), float(state.orientation), float(state.acceleration or 0.0)]  # fmt: skip


def drive(path: str, sections: dict[str, dict[str, Any]], max_steps: int | None = None) -> dict[str, Any]:
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad_rp.reactive_planner import ReactivePlanner
    from commonroad_rp.utility.utils_coordinate_system import create_coordinate_system, create_initial_ref_path

    scenario, problems = CommonRoadFileReader(path).open()
    if not problems.planning_problem_dict:
        raise ValueError(f"{path} has no planning problem")
    problem = next(iter(problems.planning_problem_dict.values()))
    config = _config(scenario, problem, problems, sections)
    coordinate_system = _tolerant(create_coordinate_system(create_initial_ref_path(scenario.lanelet_network, problem)))
    planner = ReactivePlanner(config)
    planner.set_reference_path(coordinate_system=coordinate_system)

    # the end of the goal's time window (as mp-rbfn drive's): no state after it can reach the goal
    windows = [s.time_step for s in problem.goal.state_list if s.has_value("time_step")]
    first = int(planner.x_0.time_step)
    last = max(int(getattr(w, "end", w)) for w in windows) if windows else first + 1000
    if max_steps is not None:
        last = min(last, first + int(max_steps))
    every = int(config.planning.replanning_frequency)

    planner.record_state_and_input(planner.x_0)
    call_s: list[float] = []
    call_steps: list[int] = []
    optimal: Any = None
    stopped = "time window over"
    planned_at = 0
    while True:
        if planner.goal_reached():
            stopped = "goal reached"
            break
        count = len(planner.record_state_list) - 1
        if first + count >= last:
            if max_steps is not None and count >= max_steps:
                stopped = "step limit"
            break
        if count % every == 0:
            planner.set_desired_velocity(current_speed=planner.x_0.velocity)
            t0 = time.perf_counter()
            try:
                optimal = planner.plan()
            except Exception as exc:  # a planner failure ends the drive; the answer says which
                call_s.append(time.perf_counter() - t0)
                stopped = f"planner raised {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                break
            call_s.append(time.perf_counter() - t0)
            call_steps.append(first + count)
            if not optimal:
                stopped = "no trajectory found"
                break
            planned_at = count
        k = 1 + count - planned_at  # the next state of the plan being followed
        trajectory, lon, lat = optimal  # release 2025.1: three items
        if k >= len(trajectory.state_list):
            stopped = "plan ran out"
            break
        state = trajectory.state_list[k]
        planner.record_state_and_input(state)
        planner.reset(
            initial_state_cart=state, initial_state_curv=(lon[k], lat[k]),
            collision_checker=planner.collision_checker, coordinate_system=planner.coordinate_system,
        )  # fmt: skip

    from importlib.metadata import version

    return {
        "states": [_row(s) for s in planner.record_state_list],
        "call_s": call_s,
        "call_steps": call_steps,
        "stopped": stopped,
        "dt": float(config.planning.dt),
        "wb_rear_axle_m": float(config.vehicle.wb_rear_axle),
        "config": {
            "planning": _public(config.planning),
            "sampling": _public(config.sampling),
            "debug": {k: v for k, v in _public(config.debug).items() if k in ("multiproc", "num_workers")},
            "vehicle": {"id_type_vehicle": int(config.vehicle.id_type_vehicle)},
        },
        "commonroad_reactive_planner": version("commonroad-reactive-planner"),
    }


def main() -> None:
    protocol = os.fdopen(os.dup(sys.stdout.fileno()), "w")
    sys.stdout = sys.stderr  # whatever a library prints must not enter the answer
    try:
        request = json.loads(sys.stdin.read())
        result = drive(str(request["path"]), dict(request.get("config") or {}), request.get("max_steps"))
        answer: dict[str, Any] = {"ok": True, "result": result}
    except Exception as exc:  # one line back to the project's side, the traceback on stderr
        traceback.print_exc(file=sys.stderr)
        answer = {"ok": False, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
    protocol.write(json.dumps(answer, allow_nan=True) + "\n")
    protocol.flush()
    protocol.close()


if __name__ == "__main__":
    main()
