"""The CommonRoad side of ``mp-rbfn drive``: a worker process in the CommonRoad environment.

It runs under the interpreter of ``scripts/setup-commonroad.sh`` (commonroad-io, commonroad-drivability-checker,
protobuf 3.20.2), never in the project's environment (protobuf 6), and is started as a script in isolated mode
(``python -I worker.py``), so it imports nothing of ``mp_rbfn``: only the standard library, numpy, shapely,
networkx and CommonRoad. ``mp_rbfn.planner.commonroad.bridge`` talks to it over its stdin / stdout, one JSON
object per line each way:

- ``{"op": "load", "path": P}`` -> the scenario and its (first) planning problem as plain data: lanelets, the
  route to the goal and a reference path along it, the lateral band of the road around the path, the other
  vehicles' trajectories as the scenario gives them, the goal, the ego's initial state and vehicle parameters;
- ``{"op": "goal", "states": [[step, x, y, theta, v], ...]}`` -> per state, the planning problem's own goal test;
- ``{"op": "check", "states": [[step, x, y, delta, v, theta], ...], "out_dir": D}`` -> the driven trajectory
  (KS states) checked with CommonRoad: collisions (drivability checker), goal (planning problem), written as a
  CommonRoad solution (KS, BMW 320i), read back and checked by the solution / feasibility checker.

Replies are ``{"ok": true, "result": ...}`` or ``{"ok": false, "error": "one line"}``. Units: m, rad, m/s,
time steps of the scenario's ``dt`` [s]. Positions are CommonRoad's: the centre of the vehicle's rectangle
(for the ego's KS states that is its centre of gravity; the rear axle lies ``b`` behind it).
"""

from __future__ import annotations

import json
import math
import os
import sys
import traceback
from pathlib import Path
from typing import Any

import numpy as np

# CommonRoad vehicle type of the ego by default: 2, BMW 320i, the paper's vehicle (kinematic single-track model);
# ``load`` takes another (1 Ford Escort, 3 VW Vanagon) for a model of that vehicle profile.
VEHICLE_TYPE_ID = 2
VEHICLE_TYPES = (1, 2, 3)
EXTEND_M = 200.0  # the reference path goes on this far past the route (straight, or along successors)
BAND_PROBE_M = 12.0  # how far to each side the road band is searched [m]
LANE_CHANGE_COST_M = 30.0  # route search: a lane change costs as much as this many metres of driving
SIMPLIFY_M = 0.05  # the reference path may depart this far from the lanelets' centre lines [m]


class ScenarioError(Exception):
    """A scenario the worker cannot drive (unreadable, no planning problem, no route to the goal)."""


# ------------------------------------------------------------------------------------------------ load


def _open(path: str) -> tuple[Any, Any, Any]:
    from commonroad.common.file_reader import CommonRoadFileReader

    if not Path(path).is_file():
        raise ScenarioError(f"no such scenario file: {path}")
    try:
        scenario, problems = CommonRoadFileReader(path).open()
    except Exception as exc:  # lxml, a missing element, a bad value: all "not a CommonRoad scenario"
        raise ScenarioError(f"{path} is not a readable CommonRoad scenario ({type(exc).__name__}: {exc})") from None
    if not problems.planning_problem_dict:
        raise ScenarioError(f"{path} has no planning problem")
    problem = next(iter(problems.planning_problem_dict.values()))
    return scenario, problems, problem


def _lanelets_at(network: Any, point: np.ndarray) -> list[int]:
    ids: list[int] = network.find_lanelet_by_position([np.asarray(point, dtype=float)])[0]
    return list(ids)


def _goal_lanelets(scenario: Any, problem: Any) -> list[int]:
    """The lanelets of the goal: named by the goal, else those that contain or touch its region."""
    goal = problem.goal
    named = sorted({i for ids in (goal.lanelets_of_goal_position or {}).values() for i in ids})
    if named:
        return named
    net = scenario.lanelet_network
    found: set[int] = set()
    for state in goal.state_list:
        if not state.has_value("position"):
            continue
        shape = state.position
        found.update(_lanelets_at(net, shape.center))
        if not found:
            region = shape.shapely_object
            found.update(lan.lanelet_id for lan in net.lanelets if lan.polygon.shapely_object.intersects(region))
    return sorted(found)


def _route(scenario: Any, start: list[int], goal: list[int]) -> list[int]:
    """The cheapest lanelet sequence from a start lanelet to a goal lanelet: successors cost their length,
    a change to a same-direction neighbour LANE_CHANGE_COST_M."""
    import networkx as nx

    net = scenario.lanelet_network
    graph = nx.DiGraph()
    for lan in net.lanelets:
        length = float(lan.distance[-1])
        graph.add_node(lan.lanelet_id)
        for nxt in lan.successor:
            graph.add_edge(lan.lanelet_id, nxt, weight=length)
        for adj, same in ((lan.adj_left, lan.adj_left_same_direction), (lan.adj_right, lan.adj_right_same_direction)):
            if adj is not None and same:
                graph.add_edge(lan.lanelet_id, adj, weight=LANE_CHANGE_COST_M)
    best: tuple[float, list[int]] | None = None
    for a in start:
        for b in goal:
            try:
                cost, path = nx.single_source_dijkstra(graph, a, b)
            except nx.NetworkXNoPath:
                continue
            if best is None or cost < best[0]:
                best = (float(cost), list(path))
    if best is None:
        raise ScenarioError(f"no route through the lanelet network from lanelet(s) {start} to goal lanelet(s) {goal}")
    return best[1]


def _join(parts: list[np.ndarray]) -> np.ndarray:
    pts = np.vstack(parts)
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0.05]
    return pts[keep]


def _reference(scenario: Any, route: list[int], start: np.ndarray) -> np.ndarray:
    """A polyline along the route: each lanelet's centre line; at a lane change the path goes on along the
    neighbour from the point abreast (so it changes lanes where the route does). Extended backwards from the
    start and onwards past the goal (successors first, then straight) by EXTEND_M."""
    net = scenario.lanelet_network
    parts: list[np.ndarray] = []
    anchor, trim = np.asarray(start, dtype=float), False
    for k, lid in enumerate(route):
        lan = net.find_lanelet_by_id(lid)
        centre = np.asarray(lan.center_vertices, dtype=float)
        if k + 1 < len(route) and route[k + 1] not in lan.successor:
            trim = True  # a lane change: the neighbour's centre line takes over from abreast of the anchor
            continue
        if trim:
            centre = centre[int(np.argmin(np.linalg.norm(centre - anchor, axis=1))) :]
            trim = False
        if len(centre) >= 2:
            parts.append(centre)
            anchor = centre[-1]
    # onwards along first successors, then straight
    lan = net.find_lanelet_by_id(route[-1])
    ahead = 0.0
    while lan.successor and ahead < EXTEND_M:
        lan = net.find_lanelet_by_id(lan.successor[0])
        if lan.lanelet_id in route:
            break
        parts.append(np.asarray(lan.center_vertices, dtype=float))
        ahead += float(lan.distance[-1])
    pts = _join(parts)
    head = pts[-1] - pts[-2]
    pts = np.vstack([pts, pts[-1] + EXTEND_M * head / np.linalg.norm(head)])
    tail = pts[0] - pts[1]
    pts = np.vstack([pts[0] + EXTEND_M * tail / np.linalg.norm(tail), pts])
    return _simplify(_resample(pts, 1.0), SIMPLIFY_M)


def _resample(pts: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    grid = np.r_[np.arange(0.0, s[-1], step), s[-1]]
    out = np.stack([np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1])], axis=1)
    keep = np.r_[True, np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-6]
    return out[keep]


def _simplify(pts: np.ndarray, tolerance: float) -> np.ndarray:
    """Fewer vertices, none of the dropped ones more than ``tolerance`` [m] off (the planner projects every
    candidate onto every segment: a 1 m resampled path would cost ~10x more)."""
    from shapely.geometry import LineString

    return np.asarray(LineString(pts).simplify(tolerance, preserve_topology=False).coords, dtype=float)


def _band(scenario: Any, reference: np.ndarray, route: list[int]) -> tuple[float, float]:
    """The lateral band around the reference [m] (right edge < 0 < left edge) that lies on the road (the union of
    all lanelets) everywhere along the route: the narrowest extent to each side over the route's vertices."""
    from shapely.geometry import LineString, Point
    from shapely.ops import unary_union

    net = scenario.lanelet_network
    road = unary_union([lan.polygon.shapely_object.buffer(0.01) for lan in net.lanelets])
    on_route = unary_union([net.find_lanelet_by_id(i).polygon.shapely_object for i in route])
    d = np.diff(reference, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    heading = np.r_[heading, heading[-1]]
    left_min, right_min = math.inf, math.inf
    for p, h in zip(reference, heading, strict=True):
        point = Point(p)
        if not on_route.contains(point):
            continue
        normal = np.array([-math.sin(h), math.cos(h)])
        for sign in (1.0, -1.0):
            ray = LineString([p, p + sign * BAND_PROBE_M * normal])
            piece = ray.intersection(road)
            pieces = list(getattr(piece, "geoms", [piece]))
            reach = max((g.length for g in pieces if g.distance(point) < 1e-6), default=0.0)
            if sign > 0:
                left_min = min(left_min, reach)
            else:
                right_min = min(right_min, reach)
    if not math.isfinite(left_min):
        raise ScenarioError("the reference path does not run on the route's lanelets")
    return -right_min, left_min


def _speed_limit(scenario: Any, route: list[int]) -> float | None:
    """The smallest MAX_SPEED traffic sign on the route's lanelets (or anywhere, if none is referenced) [m/s]."""
    net = scenario.lanelet_network
    signs = {s.traffic_sign_id: s for s in net.traffic_signs}
    ids = {i for lid in route for i in net.find_lanelet_by_id(lid).traffic_signs} or set(signs)
    limits = []
    for i in ids:
        for el in signs[i].traffic_sign_elements:
            if el.traffic_sign_element_id.name == "MAX_SPEED" and el.additional_values:
                try:
                    limits.append(float(el.additional_values[0]))
                except ValueError:
                    continue
    return min(limits) if limits else None


def _interval(value: Any) -> list[float] | None:
    if value is None:
        return None
    if hasattr(value, "start"):
        return [float(value.start), float(value.end)]
    return [float(value), float(value)]


def _shape_polygons(shape: Any) -> list[list[list[float]]]:
    shapes = getattr(shape, "shapes", None) or [shape]
    out = []
    for s in shapes:
        geom = s.shapely_object
        out.append(np.asarray(geom.exterior.coords, dtype=float).round(4).tolist())
    return out


def _goal(problem: Any) -> dict[str, Any]:
    states = problem.goal.state_list
    time_steps = [_interval(s.time_step) for s in states if s.has_value("time_step")]
    polys: list[list[list[float]]] = []
    velocity = orientation = None
    for s in states:
        if s.has_value("position"):
            polys += _shape_polygons(s.position)
        if s.has_value("velocity"):
            velocity = _interval(s.velocity)
        if s.has_value("orientation"):
            orientation = _interval(s.orientation)
    steps = [min(t[0] for t in time_steps if t), max(t[1] for t in time_steps if t)] if time_steps else None
    return {"time_steps": steps, "velocity": velocity, "orientation": orientation, "polygons": polys}


def _obstacle(ob: Any, dt: float) -> dict[str, Any]:
    """Its rectangle and its states [step, x, y, theta, v] (rectangle centre), initial state first."""
    shape = ob.obstacle_shape
    length = float(getattr(shape, "length", 0.0) or 0.0)
    width = float(getattr(shape, "width", 0.0) or 0.0)
    if not length:  # a circle or polygon: its bounding box, axis-aligned at orientation 0
        minx, miny, maxx, maxy = shape.shapely_object.bounds
        length, width = maxx - minx, maxy - miny
    states = [ob.initial_state]
    prediction = getattr(ob, "prediction", None)
    trajectory = getattr(prediction, "trajectory", None)
    if trajectory is not None:
        states += [s for s in trajectory.state_list if s.time_step > ob.initial_state.time_step]
    rows = []
    for s in states:
        v = float(getattr(s, "velocity", 0.0) or 0.0)
        rows.append([int(s.time_step), float(s.position[0]), float(s.position[1]), float(s.orientation or 0.0), v])
    return {"id": int(ob.obstacle_id), "length": length, "width": width, "states": rows,
            "static": trajectory is None}  # fmt: skip


def _vehicle(type_id: int = VEHICLE_TYPE_ID) -> dict[str, float]:
    import importlib

    if type_id not in VEHICLE_TYPES:
        raise ScenarioError(f"vehicle type {type_id}: CommonRoad's KS vehicles are {VEHICLE_TYPES}")
    module = importlib.import_module(f"vehiclemodels.parameters_vehicle{type_id}")
    p = getattr(module, f"parameters_vehicle{type_id}")()
    return {
        "length_m": float(p.l), "width_m": float(p.w), "a_m": float(p.a), "b_m": float(p.b),
        "steering_max_rad": float(p.steering.max), "steering_rate_max_rad_s": float(p.steering.v_max),
        "a_max_m_s2": float(p.longitudinal.a_max), "v_switch_m_s": float(p.longitudinal.v_switch),
        "v_max_m_s": float(p.longitudinal.v_max),
    }  # fmt: skip


def load(path: str, vehicle_type: int = VEHICLE_TYPE_ID) -> dict[str, Any]:
    scenario, _, problem = _open(path)
    init = problem.initial_state
    position = np.asarray(init.position, dtype=float)
    net = scenario.lanelet_network
    start = _lanelets_at(net, position)
    if not start:
        raise ScenarioError(f"the ego's initial position {position.round(2).tolist()} is on no lanelet")
    goal_ids = _goal_lanelets(scenario, problem)
    if not goal_ids:
        raise ScenarioError("the goal region lies on no lanelet")
    route = _route(scenario, start, goal_ids)
    reference = _reference(scenario, route, position)
    band = _band(scenario, reference, route)
    obstacles = [_obstacle(ob, scenario.dt) for ob in (*scenario.dynamic_obstacles, *scenario.static_obstacles)]
    lanelets = [
        {"id": int(lan.lanelet_id), "left": np.asarray(lan.left_vertices).round(3).tolist(),
         "right": np.asarray(lan.right_vertices).round(3).tolist()}
        for lan in net.lanelets
    ]  # fmt: skip
    return {
        "scenario_id": str(scenario.scenario_id),
        "planning_problem_id": int(problem.planning_problem_id),
        "dt": float(scenario.dt),
        "initial": {
            "step": int(init.time_step),
            "x": float(position[0]),
            "y": float(position[1]),
            "theta": float(init.orientation),
            "v": float(init.velocity),
            "yaw_rate": float(getattr(init, "yaw_rate", 0.0) or 0.0),
        },
        "vehicle": _vehicle(vehicle_type),
        "vehicle_type": vehicle_type,
        "route": route,
        "reference": reference.round(4).tolist(),
        "band": list(band),
        "speed_limit_m_s": _speed_limit(scenario, route),
        "goal": _goal(problem),
        "obstacles": obstacles,
        "lanelets": lanelets,
    }


# ------------------------------------------------------------------------------------------------ goal, check


class _Session:
    """The scenario of the last ``load`` (the goal test and the checks need the CommonRoad objects)."""

    def __init__(self) -> None:
        self.path: str | None = None
        self.scenario: Any = None
        self.problems: Any = None
        self.problem: Any = None
        self.vehicle_type = VEHICLE_TYPE_ID

    def load(self, path: str, vehicle_type: int = VEHICLE_TYPE_ID) -> dict[str, Any]:
        out = load(path, vehicle_type)
        self.path, self.vehicle_type = path, vehicle_type
        self.scenario, self.problems, self.problem = _open(path)
        return out

    def need(self) -> None:
        if self.scenario is None:
            raise ScenarioError("no scenario loaded (send 'load' first)")

    def goal(self, states: list[list[float]]) -> list[bool]:
        from commonroad.scenario.state import CustomState

        self.need()
        out = []
        for step, x, y, theta, v in states:
            state = CustomState(position=np.array([x, y]), orientation=float(theta), velocity=float(v),
                                time_step=int(step))  # fmt: skip
            out.append(bool(self.problem.goal.is_reached(state)))
        return out

    def check(self, states: list[list[float]], out_dir: str) -> dict[str, Any]:
        from commonroad.common.solution import (
            CommonRoadSolutionReader,
            CommonRoadSolutionWriter,
            CostFunction,
            PlanningProblemSolution,
            Solution,
            VehicleModel,
            VehicleType,
        )
        from commonroad.geometry.shape import Rectangle
        from commonroad.prediction.prediction import TrajectoryPrediction
        from commonroad.scenario.state import KSState
        from commonroad.scenario.trajectory import Trajectory
        from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import (
            create_collision_checker,
            create_collision_object,
        )
        from commonroad_dc.feasibility.solution_checker import valid_solution

        self.need()
        ks = [
            KSState(position=np.array([x, y]), steering_angle=float(delta), velocity=float(v),
                    orientation=float(theta), time_step=int(step))
            for step, x, y, delta, v, theta in states
        ]  # fmt: skip
        trajectory = Trajectory(initial_time_step=ks[0].time_step, state_list=ks)
        vehicle = _vehicle(self.vehicle_type)
        shape = Rectangle(length=vehicle["length_m"], width=vehicle["width_m"])
        checker = create_collision_checker(self.scenario)
        ego = create_collision_object(TrajectoryPrediction(trajectory=trajectory, shape=shape))
        collision_free = not checker.collide(ego)
        goal_reached, goal_index = self.problem.goal_reached(trajectory)

        solution = Solution(
            scenario_id=self.scenario.scenario_id,
            planning_problem_solutions=[
                PlanningProblemSolution(
                    planning_problem_id=self.problem.planning_problem_id, vehicle_type=VehicleType(self.vehicle_type),
                    vehicle_model=VehicleModel.KS, cost_function=CostFunction.SM1, trajectory=trajectory,
                )
            ],
        )  # fmt: skip
        os.makedirs(out_dir, exist_ok=True)
        writer = CommonRoadSolutionWriter(solution)
        name = f"solution_{solution.benchmark_id}.xml".replace(":", "_")
        writer.write_to_file(output_path=out_dir, filename=name, overwrite=True)
        path = os.path.join(out_dir, name)
        written = CommonRoadSolutionReader.open(path)
        try:
            valid, results = valid_solution(self.scenario, self.problems, written)
            reason = "valid" if valid else _infeasible(results, len(ks) - 1)
        except Exception as exc:  # the checker raises on the first failed test; its message says which
            valid, reason = False, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        return {
            "collision_free": bool(collision_free),
            "goal_reached": bool(goal_reached),
            "goal_state_index": int(goal_index),
            "solution_valid": bool(valid),
            "solution_reason": reason,
            "solution_path": os.path.abspath(path),
            "commonroad_io": _version("commonroad-io"),
            "drivability_checker": _version("commonroad-drivability-checker"),
        }


def _infeasible(results: dict[int, Any], transitions: int) -> str:
    """The solution checker's KS verdict in words: its input reconstruction stops at the first transition that no
    input within the bounds reproduces (that one last in its list)."""
    reached = min((len(r[1].state_list) for r in results.values() if not r[0]), default=0)
    return f"infeasible under the KS model (solution_feasible): no input for transition {reached} of {transitions}"


def _version(dist: str) -> str:
    from importlib.metadata import version

    return version(dist)


def _reply(out: Any, payload: dict[str, Any]) -> None:
    out.write(json.dumps(payload) + "\n")
    out.flush()


def serve(inp: Any, out: Any) -> None:
    """Answer requests from ``inp`` on ``out`` until ``inp`` closes or ``{"op": "quit"}``."""
    session = _Session()
    for line in inp:
        if not line.strip():
            continue
        try:
            request = json.loads(line)
            op = request.get("op")
            if op == "quit":
                _reply(out, {"ok": True, "result": None})
                return
            if op == "load":
                result: Any = session.load(str(request["path"]), int(request.get("vehicle_type", VEHICLE_TYPE_ID)))
            elif op == "goal":
                result = session.goal(request["states"])
            elif op == "check":
                result = session.check(request["states"], str(request["out_dir"]))
            elif op == "ping":
                result = {"commonroad_io": _version("commonroad-io")}
            else:
                raise ScenarioError(f"unknown op {op!r}")
            _reply(out, {"ok": True, "result": result})
        except ScenarioError as exc:
            _reply(out, {"ok": False, "error": str(exc)})
        except Exception as exc:
            traceback.print_exc(file=sys.stderr)
            first = str(exc).splitlines()[0] if str(exc) else ""
            _reply(out, {"ok": False, "error": f"{type(exc).__name__}: {first}"})


def main() -> None:
    protocol = os.fdopen(os.dup(sys.stdout.fileno()), "w", buffering=1)
    sys.stdout = sys.stderr  # whatever a library prints must not enter the protocol
    serve(sys.stdin, protocol)


if __name__ == "__main__":
    main()
