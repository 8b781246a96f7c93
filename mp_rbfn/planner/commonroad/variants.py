"""Variants of a CommonRoad scenario, written with commonroad-io (run it in the CommonRoad environment, like
``worker.py``: ``python -I variants.py SRC.xml OUT.xml [--obstacle-speed V] [--speed-factor F] [--shift-start M]
[--drop ID,ID] [--add-follower GAP_M:SPEED] [--config-id N]``).

- ``--obstacle-speed V`` / ``--speed-factor F``: every dynamic obstacle drives its own path at V [m/s] (or F times
  its speeds) from its initial position; beyond the end of its path it goes on straight;
- ``--shift-start M``: the ego's initial position moves M [m] along its lanelet's centre line (heading along it);
- ``--drop ID,ID``: remove these obstacles;
- ``--add-follower GAP:V``: a vehicle GAP [m] ahead of the ego's start along its lanelet's centre line (and on
  along successors), driving at V [m/s] for the scenario's length.

The scenario id's configuration id becomes ``--config-id`` (default: 100 more), so the variant is another
scenario. Used by tests/planner to show that ``mp-rbfn drive`` is not tuned to the shipped scenarios.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np


def _resample_path(points: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions [len(s), 2] and headings at arc lengths ``s`` along ``points``, straight on past its end."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-6]
    points = points[keep]
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    d = np.diff(points, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    along = s - cum[idx]
    pos = points[idx] + along[:, None] * np.stack([np.cos(heading[idx]), np.sin(heading[idx])], axis=1)
    return pos, heading[idx]


def _retime(ob: Any, dt: float, speed: float | None, factor: float | None) -> None:
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.trajectory import Trajectory

    states = [ob.initial_state, *ob.prediction.trajectory.state_list]
    path = np.array([s.position for s in states], dtype=float)
    v_old = np.array([float(getattr(s, "velocity", 0.0) or 0.0) for s in states])
    v_new = np.full(len(states), speed) if speed is not None else v_old * float(factor or 1.0)
    s_new = np.r_[0.0, np.cumsum(0.5 * (v_new[1:] + v_new[:-1]) * dt)]
    if len(path) < 2 or np.linalg.norm(path[-1] - path[0]) < 1e-6:
        theta = float(ob.initial_state.orientation)
        path = np.vstack([path[0], path[0] + [math.cos(theta), math.sin(theta)]])
    pos, heading = _resample_path(path, s_new)
    new = []
    for k, st in enumerate(states):
        st = st.__class__(**{a: getattr(st, a) for a in st.attributes if getattr(st, a, None) is not None})
        st.position = pos[k]
        st.orientation = float(heading[k])
        st.velocity = float(v_new[k])
        if hasattr(st, "acceleration"):
            st.acceleration = 0.0
        new.append(st)
    ob.initial_state = new[0]
    ob.prediction = TrajectoryPrediction(Trajectory(new[1].time_step, new[1:]), ob.obstacle_shape)


def _centre_line_from(scenario: Any, position: np.ndarray, length: float) -> np.ndarray:
    """The centre line from the point of the ego's lanelet nearest ``position``, on along first successors."""
    net = scenario.lanelet_network
    lid = net.find_lanelet_by_position([position])[0][0]
    lan = net.find_lanelet_by_id(lid)
    centre = np.asarray(lan.center_vertices, dtype=float)
    i = int(np.argmin(np.linalg.norm(centre - position, axis=1)))
    parts, total = [centre[i:]], float(np.sum(np.linalg.norm(np.diff(centre[i:], axis=0), axis=1)))
    while lan.successor and total < length:
        lan = net.find_lanelet_by_id(lan.successor[0])
        c = np.asarray(lan.center_vertices, dtype=float)
        parts.append(c)
        total += float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))
    return np.vstack(parts)


def _shift_start(scenario: Any, problem: Any, metres: float) -> None:
    net = scenario.lanelet_network
    init = problem.initial_state
    lid = net.find_lanelet_by_position([np.asarray(init.position)])[0][0]
    from shapely.geometry import LineString, Point

    centre = np.asarray(net.find_lanelet_by_id(lid).center_vertices, dtype=float)
    line = LineString(centre)
    s0 = float(line.project(Point(np.asarray(init.position, dtype=float))))  # exact, not the nearest vertex
    pos, heading = _resample_path(centre, np.array([float(np.clip(s0 + metres, 0.0, line.length))]))
    init.position = pos[0]
    init.orientation = float(heading[0])


def _add_follower(scenario: Any, problem: Any, gap: float, speed: float, steps: int) -> None:
    from commonroad.geometry.shape import Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.state import InitialState, KSState
    from commonroad.scenario.trajectory import Trajectory

    init = problem.initial_state
    line = _centre_line_from(scenario, np.asarray(init.position, dtype=float), gap + speed * steps * scenario.dt + 10)
    s = gap + speed * scenario.dt * np.arange(steps + 1)
    pos, heading = _resample_path(line, s)
    shape = Rectangle(4.8, 2.0)
    first = InitialState(position=pos[0], orientation=float(heading[0]), velocity=speed, acceleration=0.0,
                         yaw_rate=0.0, slip_angle=0.0, time_step=0)  # fmt: skip
    states = [KSState(position=pos[k], orientation=float(heading[k]), velocity=speed, steering_angle=0.0,
                      time_step=k) for k in range(1, steps + 1)]  # fmt: skip
    ob = DynamicObstacle(scenario.generate_object_id(), ObstacleType.CAR, shape, first,
                         TrajectoryPrediction(Trajectory(1, states), shape))  # fmt: skip
    scenario.add_objects(ob)


def main(argv: list[str] | None = None) -> None:
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src")
    p.add_argument("out")
    p.add_argument("--obstacle-speed", type=float)
    p.add_argument("--speed-factor", type=float)
    p.add_argument("--shift-start", type=float)
    p.add_argument("--drop", default="")
    p.add_argument("--add-follower", default=None, metavar="GAP:SPEED")
    p.add_argument("--config-id", type=int, default=None, help="the variant's configuration id (default: +100)")
    a = p.parse_args(argv)
    scenario, problems = CommonRoadFileReader(a.src).open()
    problem = next(iter(problems.planning_problem_dict.values()))
    for oid in [int(i) for i in a.drop.split(",") if i.strip()]:
        scenario.remove_obstacle(scenario.obstacle_by_id(oid))
    if a.obstacle_speed is not None or a.speed_factor is not None:
        for ob in scenario.dynamic_obstacles:
            _retime(ob, scenario.dt, a.obstacle_speed, a.speed_factor)
    if a.shift_start:
        _shift_start(scenario, problem, a.shift_start)
    if a.add_follower:
        gap, speed = (float(x) for x in a.add_follower.split(":"))
        steps = max((ob.prediction.final_time_step for ob in scenario.dynamic_obstacles), default=100)
        _add_follower(scenario, problem, gap, speed, int(steps))
    sid = scenario.scenario_id
    sid.configuration_id = a.config_id if a.config_id is not None else int(sid.configuration_id or 1) + 100
    writer = CommonRoadFileWriter(scenario, problems, author=scenario.author or "mp-rbfn tests",
                                  affiliation=scenario.affiliation or "", source=scenario.source or "",
                                  tags=scenario.tags or set())  # fmt: skip
    writer.write_to_file(a.out, OverwriteExistingFile.ALWAYS)


if __name__ == "__main__":
    main()
