"""``mp-rbfn drive``: CommonRoad scenarios driven through a real server (loopback, the default model), read and
checked by the real commonroad-io and drivability checker in their own environment (scripts/setup-commonroad.sh).

Besides the two shipped scenarios (tests/fixtures/scenarios) it drives variants generated from them with
commonroad-io (mp_rbfn/planner/commonroad/variants.py): other obstacle speeds, other start points, traffic
dropped or added, so that nothing here is tuned to the two.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from mp_rbfn.cli import main
from mp_rbfn.kernel.contract import REPO_MODELS_DIR
from mp_rbfn.planner.commonroad import bridge
from mp_rbfn.planner.commonroad.bridge import CommonRoadWorker
from mp_rbfn.planner.commonroad.drive import DriveResult, drive
from mp_rbfn.planner.timing import PHASES
from mp_rbfn.service.launch import ServerProcess, start_server

SCENARIOS = Path(__file__).resolve().parents[1] / "fixtures" / "scenarios"
OVERTAKE = SCENARIOS / "ZAM_Over-1_1_dynamic_1vehicle_10m-s.xml"
JUNCTION = SCENARIOS / "ZAM_Tjunction-1_23_T-1.xml"
VARIANTS = Path(bridge.__file__).with_name("variants.py")
SPEC_KEYS = {"scenario", "goal_reached", "collision_free", "solution_valid", "min_distance_m", "steps",
             "step_latency_ms", "step_phases_ms",
             # the driven longitudinal motion (issue 25): steps in a between 0.1 s steps, jerk, whether a0 was carried
             "max_accel_step_m_s2", "max_jerk_m_s3", "rms_jerk_m_s3", "max_abs_accel_m_s2",
             "initial_acceleration"}  # fmt: skip


def _python() -> Path | None:
    try:
        return bridge.commonroad_python()
    except bridge.CommonRoadError:
        return None


if _python() is None and os.environ.get("CI"):  # CI installs it (scripts/test.sh): never skip there
    raise RuntimeError("the CommonRoad environment is missing in CI: scripts/setup-commonroad.sh did not run")

pytestmark = [
    pytest.mark.skipif(_python() is None, reason="no CommonRoad environment (run scripts/setup-commonroad.sh)"),
    pytest.mark.skipif(not (REPO_MODELS_DIR / "mp-rbfn" / "1" / "model.onnx").exists(), reason="no default model"),
]


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    srv = start_server(REPO_MODELS_DIR)
    yield srv
    assert srv.stop() == 0


@pytest.fixture(scope="module")
def worker() -> Iterator[CommonRoadWorker]:
    with CommonRoadWorker() as w:
        yield w


def variant(src: Path, out: Path, *flags: str) -> Path:
    """Write a variant of ``src`` with variants.py in the CommonRoad environment."""
    subprocess.run([str(_python()), "-I", str(VARIANTS), str(src), str(out), *flags], check=True, capture_output=True)
    return out


def assert_solved(result: DriveResult) -> None:
    s = result.spec_summary()
    assert s["goal_reached"] and s["collision_free"], result.summary_lines()
    assert s["solution_valid"], result.check["solution_reason"]
    assert result.stopped == "goal reached"
    assert s["min_distance_m"] is None or s["min_distance_m"] > 0.0
    assert s["step_latency_ms"]["p99"] >= s["step_latency_ms"]["p50"] > 0.0
    assert Path(result.check["solution_path"]).stat().st_size > 1000


def test_drive_overtake_cli_json_solution_and_figures(server: ServerProcess, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    code = main(["drive", str(OVERTAKE), "--grpc", server.grpc_target, "--out", str(tmp_path), "--json"])
    captured = capsys.readouterr()
    summary = json.loads(captured.out)  # stdout: the SPEC object alone; progress goes to stderr
    # issue 26: a drive printed nothing for ~50 s; now a line per ~10 % of the steps and one per phase
    progress = [line for line in captured.err.splitlines() if line.startswith("drive ZAM_Over-1_1: ")]
    assert "step 1 of at most" in progress[0] and len(progress) >= 5, captured.err
    assert any("CommonRoad checks" in line for line in progress) and "drawing the figures" in progress[-1]
    assert set(summary) == SPEC_KEYS and set(summary["step_latency_ms"]) == {"p50", "p99"}
    assert summary["scenario"] == "ZAM_Over-1_1"
    assert summary["initial_acceleration"] is False  # the paper's model: a(0) free, nothing to carry
    assert summary["max_jerk_m_s3"] >= summary["rms_jerk_m_s3"] > 0.0
    assert summary["max_accel_step_m_s2"] == pytest.approx(summary["max_jerk_m_s3"] * 0.1)  # one step of 0.1 s
    assert summary["goal_reached"] and summary["collision_free"] and summary["solution_valid"], summary
    assert code == 0
    assert 30 <= summary["steps"] <= 80  # ~155 m at ~20 m/s within the goal's 8 s
    assert summary["min_distance_m"] > 0.0
    # where a step goes (planner.timing): every phase, the planning step is SPEC's step latency, the whole step more
    phases = summary["step_phases_ms"]
    assert set(phases) == set(PHASES) and all(0.0 < p["p50"] <= p["p99"] for p in phases.values())
    assert phases["planning"] == pytest.approx(summary["step_latency_ms"], rel=1e-9)
    assert phases["server"]["p50"] < phases["service"]["p50"] and phases["planning"]["p50"] < phases["step"]["p50"]
    details = json.loads((tmp_path / "drive.json").read_text())
    assert details["transport"] == "grpc" and details["solution_check"] == "valid"
    solution = Path(details["solution"])
    assert solution.parent == tmp_path and "KS2" in solution.name  # kinematic single-track, BMW 320i
    text = solution.read_text()
    assert (
        'benchmark_id="KS2:SM1:ZAM_Over-1_1:' in text
        and "<ksTrajectory" in text
        and text.count("<ksState>") == summary["steps"] + 1
    )
    assert (tmp_path / "ZAM_Over-1_1.png").stat().st_size > 30_000
    assert 10_000 < (tmp_path / "ZAM_Over-1_1.gif").stat().st_size < 3_000_000
    from PIL import Image

    with Image.open(tmp_path / "ZAM_Over-1_1.gif") as gif:
        assert gif.size == (640, 640) and gif.n_frames > 20  # was 360 x 360


def test_drive_junction_over_rest(server: ServerProcess, worker: CommonRoadWorker, tmp_path: Path) -> None:
    result = drive(JUNCTION, "rest", server.http_url, tmp_path, worker)
    assert_solved(result)
    assert result.transport == "rest"
    # the goal is the lanelet after the turn at time step 146-147: on time, turned left by more than 60 degrees
    assert result.cg_states()[-1, 0] in (146, 147)
    assert result.ks[-1, 4] - result.ks[0, 4] > 1.0
    _figures_show_the_ego(result)


def _figures_show_the_ego(result: DriveResult) -> None:
    """Issue 26: the figures framed the whole ~190 m goal region (the vehicles a few pixels) and the still had no start
    or time markers. The still frames the driven path and the goal near it; the animation follows the ego."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from mp_rbfn.planner.commonroad import plots

    goal = np.vstack(result.problem.goal.polygons)
    x0, x1, y0, y1 = plots._view(result)
    path = result.ks[:, :2]
    assert (path >= [x0, y0]).all() and (path <= [x1, y1]).all()
    assert np.ptp(goal[:, 1]) > 150 and y1 - y0 < np.ptp(path[:, 1]) + 2 * (plots.GOAL_VIEW_M + 12.0) + 1e-6
    half = plots._follow_half_m(result)
    assert 20.0 <= half <= 45.0
    for k in range(len(result.plans)):
        fx0, fx1, fy0, fy1 = plots._follow(result, k, half)
        for x, y in (result.ks[k, :2], result.plans[k][-1, :2]):  # the ego and where its plan ends: in the frame
            assert fx0 < x < fx1 and fy0 < y < fy1, k
    fig, ax = plt.subplots()
    plots._markers(ax, result, 5)
    labels = [t.get_text() for t in ax.texts]
    assert labels[:3] == ["2 s", "4 s", "6 s"] and "ego start" in ax.get_legend_handles_labels()[1]
    assert len(ax.collections) == 2 + len(result.problem.scenario.obstacles)  # ego, start, each other vehicle
    plt.close(fig)


@pytest.mark.parametrize(
    ("name", "src", "flags"),
    [
        ("overtake, obstacle at 13 m/s", OVERTAKE, ("--obstacle-speed", "13")),
        ("overtake, 10 m further back, obstacle at 7 m/s", OVERTAKE, ("--shift-start", "-10", "--obstacle-speed", "7")),
        ("overtake a platoon: a second vehicle 45 m ahead at 10 m/s", OVERTAKE, ("--add-follower", "45:10")),
        ("junction, two crossing vehicles dropped", JUNCTION, ("--drop", "1,5")),
        ("junction, traffic 25 % faster, start 3 m on", JUNCTION, ("--speed-factor", "1.25", "--shift-start", "3")),
    ],
)
def test_variants_are_driven_too(
    server: ServerProcess, worker: CommonRoadWorker, tmp_path: Path, name: str, src: Path, flags: tuple[str, ...]
) -> None:
    path = variant(src, tmp_path / "variant.xml", *flags)
    result = drive(path, "grpc", server.grpc_target, tmp_path / "out", worker)
    assert result.problem.scenario_id != src.stem.split("_dynamic")[0]  # another scenario id
    assert_solved(result)


def test_exit_1_and_an_invalid_solution_when_the_goal_is_not_reached(server: ServerProcess, tmp_path: Path) -> None:
    code = main(["drive", str(OVERTAKE), "--grpc", server.grpc_target, "--out", str(tmp_path), "--max-steps", "5",
                 "--no-figures"])  # fmt: skip
    details = json.loads((tmp_path / "drive.json").read_text())
    assert code == 1
    assert details["steps"] == 5 and not details["goal_reached"] and not details["solution_valid"]
    assert details["collision_free"]
    assert "GoalNotReached" in details["solution_check"]  # CommonRoad's own solution checker says why


def test_bad_scenario_files_exit_2_with_one_line(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    missing = tmp_path / "nope.xml"
    not_xml = tmp_path / "notes.xml"
    not_xml.write_text("hello\n")
    broken = tmp_path / "broken.xml"
    broken.write_text('<?xml version="1.0"?>\n<commonRoad timeStepSize="0.1"><lanelet id="1"></commonRoad>\n')
    for path, words in ((missing, "no such scenario file"), (not_xml, "not a CommonRoad scenario"),
                        (broken, "not a readable CommonRoad scenario")):  # fmt: skip
        assert main(["drive", str(path)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("mp-rbfn drive: error:") and words in err and "\n" not in err


def test_missing_commonroad_environment_exits_2(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    code = main(["drive", str(OVERTAKE), "--commonroad-python", str(tmp_path / "no-python")])
    assert code == 2
    assert "setup-commonroad.sh" in capsys.readouterr().err


def test_help_explains(capsys) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit) as exc:
        main(["drive", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for words in ("CommonRoad", "--json", "--grpc", "--rest", "setup-commonroad.sh", "Exit 0 only"):
        assert words in out
