"""``mp-rbfn compare``: MP-RBFN's planner and CommonRoad's reactive planner on a short CommonRoad scenario, through a
real server (loopback, the default model) and the real reactive planner, commonroad-io and drivability checker in
the CommonRoad environment (scripts/setup-commonroad.sh); and the evaluator against trajectories whose figures are
known by construction.

The short scenario is the shipped overtake with the ego's start 100 m further on (variants.py): the vehicle it
overtook is behind it, the goal in the left lane ~2.5 s ahead, so each planner needs ~25 steps (~1 min for all on
2 loaded cores).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.cli import main
from mp_rbfn.kernel.contract import REPO_MODELS_DIR
from mp_rbfn.planner.commonroad import bridge, compare
from mp_rbfn.planner.commonroad.bridge import CommonRoadWorker
from mp_rbfn.planner.commonroad.drive import load
from mp_rbfn.planner.commonroad.plots import margin_summary, plot_comparison
from mp_rbfn.service.launch import ServerProcess, start_server

SCENARIOS = Path(__file__).resolve().parents[1] / "fixtures" / "scenarios"
OVERTAKE = SCENARIOS / "ZAM_Over-1_1_dynamic_1vehicle_10m-s.xml"
VARIANTS = Path(bridge.__file__).with_name("variants.py")
KEYS = {"scenario", "planner", "config", "goal_reached", "collision_free", "solution_valid", "solution_check",
        "min_distance_m", "max_jerk_m_s3", "rms_jerk_m_s3", "max_abs_accel_m_s2", "max_lat_accel_m_s2",
        "time_to_goal_s", "steps", "calls", "planning_ms_per_call", "planning_ms_per_0_1s", "stopped", "solution",
        "extra"}  # fmt: skip


def _python() -> Path | None:
    try:
        path = bridge.commonroad_python()
    except bridge.CommonRoadError:
        return None
    found = subprocess.run([str(path), "-I", "-c", "import commonroad_rp.reactive_planner"], capture_output=True)
    return path if found.returncode == 0 else None


PYTHON = _python()
if PYTHON is None and os.environ.get("CI"):  # CI installs it (scripts/test.sh): never skip there
    raise RuntimeError("no CommonRoad environment with the reactive planner in CI: scripts/setup-commonroad.sh")
needs_commonroad = pytest.mark.skipif(
    PYTHON is None, reason="no CommonRoad environment with the reactive planner (run scripts/setup-commonroad.sh)"
)
needs_model = pytest.mark.skipif(not (REPO_MODELS_DIR / "mp-rbfn").is_dir(), reason="no default model")


@pytest.fixture(scope="module")
def worker() -> Iterator[CommonRoadWorker]:
    with CommonRoadWorker() as w:
        yield w


@pytest.fixture(scope="module")
def short_overtake(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("compare") / "short_overtake.xml"
    subprocess.run([str(PYTHON), "-I", str(VARIANTS), str(OVERTAKE), str(out), "--shift-start", "100"], check=True,
                   capture_output=True)  # fmt: skip
    return out


# ------------------------------------------------------------------ the evaluator on known trajectories


def _dense_boundary(centre: np.ndarray, heading: float, length: float, width: float, n: int = 2000) -> np.ndarray:
    """Points every ~3 mm along a rectangle's boundary (an independent distance reference)."""
    u = np.linspace(0.0, 4.0, n, endpoint=False)
    side, f = np.floor(u).astype(int), u - np.floor(u)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]) * [length / 2, width / 2]
    local = corners[side] + f[:, None] * (corners[side + 1] - corners[side])
    c, s = math.cos(heading), math.sin(heading)
    return centre + local @ np.array([[c, s], [-s, c]])


@needs_commonroad
def test_evaluator_on_a_known_braking_trajectory(worker: CommonRoadWorker, tmp_path: Path) -> None:
    """From the overtake's initial state (20 m/s) straight along its heading with jerk -10 m/s^3 for 1 s: the
    figures are known (jerk 10, max |a| 9.5, no lateral acceleration), the vehicle ahead (10 m/s, 23.5 m centre to
    centre) is not reached, the goal (155 m ahead) neither, and CommonRoad's solution checker says so."""
    problem = load(OVERTAKE, worker)
    t = 0.1 * np.arange(11)
    s = 20.0 * t - 10.0 * t**3 / 6.0
    x0, y0, th0 = problem.start.x, problem.start.y, problem.start.theta
    ks = np.column_stack([x0 + s * math.cos(th0), y0 + s * math.sin(th0), np.zeros_like(t), 20.0 - 5.0 * t**2,
                          np.full_like(t, th0)])  # fmt: skip
    check = compare.check_states(worker, problem, ks, tmp_path)
    e = compare.evaluate(problem, ks, check, [0.02, 0.04], planner="reactive", config="known", stopped="test")

    assert e.scenario == "ZAM_Over-1_1" and e.steps == 10 and e.calls == 2
    assert e.collision_free and not e.goal_reached and e.time_to_goal_s is None
    assert not e.solution_valid and "GoalNotReached" in e.solution_check
    assert e.max_jerk_m_s3 == pytest.approx(10.0, rel=1e-6) and e.rms_jerk_m_s3 == pytest.approx(10.0, rel=1e-6)
    assert e.max_abs_accel_m_s2 == pytest.approx(9.5, rel=1e-6) and e.max_lat_accel_m_s2 == 0.0
    assert e.planning_ms_per_call == pytest.approx({"p50": 30.0, "p99": 39.8, "mean": 30.0})
    assert e.planning_ms_per_0_1s == pytest.approx(6.0)  # 60 ms of planning for 1 s driven
    # the minimum distance, against dense points on both rectangles at each step (CommonRoad's centres: the ego's
    # centre of gravity b ahead of its rear axle, the other vehicle's states from the scenario file)
    (other,) = problem.scenario.obstacles
    vehicle = problem.vehicle
    best = math.inf
    for k in range(len(t)):
        cx, cy = problem.centre(ks[k, 0], ks[k, 1], ks[k, 4])
        ego = _dense_boundary(np.array([cx, cy]), th0, vehicle.length_m, vehicle.width_m)
        ox, oy, oth = other.predict(np.array([t[k]]))[0]
        theirs = _dense_boundary(np.array([ox, oy]), oth, 4.8, 2.0)
        best = min(best, float(np.min(np.linalg.norm(ego[:, None, :] - theirs[None, ::2, :], axis=-1))))
    assert 1.0 < best < 20.0
    assert e.min_distance_m == pytest.approx(best, abs=0.02)


@needs_commonroad
def test_evaluator_sees_a_collision(worker: CommonRoadWorker, tmp_path: Path) -> None:
    # on at 20 m/s for 4 s straight along the initial heading: into the vehicle ahead at 10 m/s
    problem = load(OVERTAKE, worker)
    t = 0.1 * np.arange(41)
    x0, y0, th0 = problem.start.x, problem.start.y, problem.start.theta
    ks = np.column_stack([x0 + 20.0 * t * math.cos(th0), y0 + 20.0 * t * math.sin(th0), np.zeros_like(t),
                          np.full_like(t, 20.0), np.full_like(t, th0)])  # fmt: skip
    e = compare.evaluate(problem, ks, compare.check_states(worker, problem, ks, tmp_path), [0.01], planner="mp-rbfn",
                         config="known", stopped="test")  # fmt: skip
    assert not e.collision_free and e.min_distance_m == 0.0 and not e.solution_valid
    assert e.max_jerk_m_s3 == e.max_abs_accel_m_s2 == e.max_lat_accel_m_s2 == 0.0


# ------------------------------------------------------------------ the reactive planner's side


def test_tuned_configurations_by_map() -> None:
    over = compare.tuned_config("ZAM_Over-1_101")
    junction = compare.tuned_config("ZAM_Tjunction-1_123_T-1")
    assert over is not None and over[0].endswith("ZAM_Over-1_1.yaml") and over[1]["sampling"]["t_min"] == 0.2
    assert junction is not None and junction[1]["planning"]["low_vel_mode_threshold"] == 2.0
    assert compare.tuned_config("DEU_Muc-1_1_T-1") is None


@needs_commonroad
def test_coordinate_system_answers_none_outside_its_domain() -> None:
    """commonroad-clcs 2025.x raises outside the projection domain, where the reactive planner expects None (and
    waits forever for a checking process that raised): the worker's coordinate system answers None there."""
    code = f"""
import importlib.util, json
spec = importlib.util.spec_from_file_location("reactive_worker", {str(compare.REACTIVE_WORKER)!r})
rw = importlib.util.module_from_spec(spec); spec.loader.exec_module(rw)
from commonroad.common.file_reader import CommonRoadFileReader
from commonroad_rp.utility.utils_coordinate_system import create_coordinate_system, create_initial_ref_path
scenario, problems = CommonRoadFileReader({str(OVERTAKE)!r}).open()
problem = next(iter(problems.planning_problem_dict.values()))
cs = create_coordinate_system(create_initial_ref_path(scenario.lanelet_network, problem))
tolerant = rw._tolerant(cs)
far = float(cs.ref_pos[-1]) + 1000.0
try:
    cs.convert_to_cartesian_coords(far, 0.0)
    raised = None
except Exception as exc:
    raised = type(exc).__name__
print(json.dumps({{"raised": raised, "tolerant": tolerant.convert_to_cartesian_coords(far, 0.0),
                  "inside": list(map(float, tolerant.convert_to_cartesian_coords(50.0, 1.0))),
                  "reference": list(map(float, cs.convert_to_cartesian_coords(50.0, 1.0)))}}))
"""
    done = subprocess.run([str(PYTHON), "-I", "-c", code], capture_output=True, text=True, check=True)
    answer = json.loads(done.stdout.strip().splitlines()[-1])
    assert answer["raised"] == "CurvilinearProjectionDomainLongitudinalError"
    assert answer["tolerant"] is None
    assert answer["inside"] == pytest.approx(answer["reference"], abs=1e-9)


@needs_commonroad
def test_reactive_defaults_are_its_own(short_overtake: Path) -> None:
    run = compare.run_reactive(short_overtake, {}, max_steps=1)
    assert run.version == "2025.1" and run.stopped == "step limit"
    assert run.states.shape == (2, 7) and len(run.call_s) == 1 and run.call_s[0] > 0.0
    assert run.states[1, 0] == run.states[0, 0] + 1  # one time step on
    planning, sampling = run.config["planning"], run.config["sampling"]
    assert (planning["time_steps_computation"], planning["replanning_frequency"], sampling["t_min"]) == (60, 3, 0.4)
    assert run.config["debug"] == {"multiproc": True, "num_workers": 6}


@needs_commonroad
def test_a_solution_off_the_ks_model_says_which_transition(
    worker: CommonRoadWorker, short_overtake: Path, tmp_path: Path
) -> None:
    # the tuned reactive planner's drive is a valid KS solution; turned by 0.2 rad at one step, that step cannot be
    # reached with any input within the bounds, and the solution checker's reconstruction stops there
    problem = load(short_overtake, worker)
    run = compare.run_reactive(short_overtake, compare.REACTIVE_TUNED["ZAM_Over"][1])
    ks = run.states[:, 1:6].copy()
    assert compare.check_states(worker, problem, ks, tmp_path / "as-driven")["solution_valid"]
    ks[10, 4] += 0.2
    check = compare.check_states(worker, problem, ks, tmp_path / "turned")
    assert check["goal_reached"] and check["collision_free"] and not check["solution_valid"]
    assert check["solution_reason"].endswith(f"no input for transition 10 of {len(ks) - 1}")


# ------------------------------------------------------------------ the comparison


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    srv = start_server(REPO_MODELS_DIR)
    yield srv
    assert srv.stop() == 0


@needs_commonroad
@needs_model
def test_compare_a_short_scenario_json(server: ServerProcess, short_overtake: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    code = main(["compare", str(short_overtake), "--grpc", server.grpc_target, "--out", str(tmp_path), "--json",
                 "--planners", "mp-rbfn,reactive-tuned", "--plot", str(tmp_path / "margins.png")])  # fmt: skip
    printed = capsys.readouterr()
    lines = printed.out.strip().splitlines()
    assert code == 0
    # --plot: the figure, and the margins compared (on stderr beside --json's objects)
    assert (tmp_path / "margins.png").stat().st_size > 10_000
    assert "reactive-tuned against mp-rbfn: margin at least as large in" in printed.err
    found = [json.loads(line) for line in lines]
    assert [f["planner"] for f in found] == ["mp-rbfn", "reactive-tuned"]
    assert json.loads((tmp_path / "compare.json").read_text()) == found
    for f in found:
        assert set(f) == KEYS and f["scenario"] == "ZAM_Over-1_101"
        # both reach the goal, clear of the vehicle left behind; each drive stops at its first state in the goal,
        # which CommonRoad's goal test finds at the same index
        assert f["goal_reached"] and f["collision_free"] and f["solution_valid"], f
        assert f["stopped"] == "goal reached" and f["time_to_goal_s"] == pytest.approx(0.1 * f["steps"])
        assert 15 <= f["steps"] <= 45 and f["min_distance_m"] > 50.0
        assert f["max_jerk_m_s3"] >= f["rms_jerk_m_s3"] > 0.0 and 0.0 < f["max_abs_accel_m_s2"] < 11.5
        assert 0.0 < f["max_lat_accel_m_s2"] < 6.0  # a lane change to the left
        p = f["planning_ms_per_call"]
        assert p["p99"] >= p["p50"] > 0.0
        solution = Path(f["solution"])
        assert solution.parent == tmp_path / "ZAM_Over-1_101" / f["planner"] and solution.stat().st_size > 1000
        assert solution.read_text().count("<ksState>") == f["steps"] + 1
    ours, theirs = found
    assert ours["calls"] == ours["steps"]  # a plan every 0.1 s
    assert ours["planning_ms_per_0_1s"] == pytest.approx(ours["planning_ms_per_call"]["mean"])
    assert ours["extra"]["model"] == "mp-rbfn"
    # the tuned configuration plans every 3 steps, 2 s ahead, from 0.2 s
    assert theirs["calls"] == math.ceil(theirs["steps"] / 3)
    assert theirs["planning_ms_per_0_1s"] == pytest.approx(
        theirs["planning_ms_per_call"]["mean"] * theirs["calls"] / theirs["steps"]
    )
    config = theirs["extra"]["reactive_config"]
    assert config["planning"]["time_steps_computation"] == 20 and config["sampling"]["t_min"] == 0.2
    assert theirs["config"].endswith("configurations/ZAM_Over-1_1.yaml")


@needs_commonroad
@pytest.mark.skipif(not (REPO_MODELS_DIR / "mp-rbfn-a0").is_dir(), reason="no a0 model")
def test_compare_drives_the_a0_model_carrying_the_cars_acceleration(  # type: ignore[no-untyped-def]
    server: ServerProcess, short_overtake: Path, tmp_path: Path, capsys
) -> None:
    code = main(["compare", str(short_overtake), "--grpc", server.grpc_target, "--out", str(tmp_path), "--json",
                 "--planners", "mp-rbfn-a0"])  # fmt: skip
    assert code == 0
    (found,) = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert found["planner"] == "mp-rbfn-a0" and found["extra"]["model"] == "mp-rbfn-a0"
    assert found["extra"]["initial_acceleration"]  # the planner learned from the service that the model takes a0
    assert found["goal_reached"] and found["collision_free"] and found["solution_valid"], found
    assert found["max_jerk_m_s3"] <= 10.0  # the OCP's own bound, now that every plan starts at the car's a
    assert Path(found["solution"]).parent == tmp_path / "ZAM_Over-1_101" / "mp-rbfn-a0"


def test_bad_arguments_exit_2(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["compare", str(OVERTAKE), "--planners", "mp-rbfn,frenet"]) == 2
    assert "--planners takes some of mp-rbfn, mp-rbfn-a0, reactive, reactive-tuned" in capsys.readouterr().err
    assert main(["compare", str(tmp_path / "nope.xml")]) == 2
    assert "no such scenario file" in capsys.readouterr().err
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    assert main(["compare", str(OVERTAKE), "--plot", str(blocked / "margins.png")]) == 2  # before any drive
    assert "--plot" in capsys.readouterr().err
    assert main(["compare", str(OVERTAKE), "--commonroad-python", str(tmp_path / "no-python")]) == 2
    assert "setup-commonroad.sh" in capsys.readouterr().err


def test_help_explains(capsys) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for words in ("reactive planner", "--json", "reactive-tuned", "valid_solution", "setup-commonroad.sh"):
        assert words in out


def test_margin_summary_counts_scenarios_with_traffic() -> None:
    margins = {("a", "p"): 1.0, ("a", "q"): 1.25, ("b", "p"): 2.0, ("b", "q"): 1.5, ("c", "p"): None, ("c", "q"): None}
    rows = [{"scenario": s, "planner": p, "min_distance_m": m} for (s, p), m in margins.items()]
    (line,) = margin_summary(rows)
    assert line == ("q against p: margin at least as large in 1 of 2 scenarios with other vehicles; "
                    "difference mean -0.125 m, smallest -0.500 m")  # fmt: skip
    assert margin_summary(rows[:1]) == []  # one planner: nothing to compare
    # a drive short of its goal does not count (it keeps its distance by stopping); with none left, the line says so
    short = [r | {"goal_reached": not (r["scenario"] == "b" and r["planner"] == "q")} for r in rows]
    (line,) = margin_summary(short)
    assert "at least as large in 1 of 1 " in line and "+0.250 m" in line and "(1 left out" in line
    (line,) = margin_summary([r for r in short if r["scenario"] == "b"])
    assert line.startswith("q against p: no scenario where both drove among other vehicles (1 left out")


def test_plot_comparison_draws_a_figure(tmp_path: Path) -> None:
    keys = ("min_distance_m", "max_jerk_m_s3", "rms_jerk_m_s3")
    rows = [{"scenario": s, "planner": p, **dict(zip(keys, (m, 12.0 * m, 3.0 * m), strict=True))}
            for s, p, m in (("a", "p", 1.0), ("a", "q", 1.5), ("b", "p", 0.5))]  # fmt: skip
    rows.append({"scenario": "b", "planner": "q", "min_distance_m": None, "max_jerk_m_s3": 2.0, "rms_jerk_m_s3": 1.0})
    out = plot_comparison(rows, tmp_path / "sub" / "margins.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
