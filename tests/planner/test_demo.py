"""The planner closed loop against the real server (models/, the default model) over gRPC and REST."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.cli import main
from mp_rbfn.kernel.contract import REPO_MODELS_DIR
from mp_rbfn.planner import demo
from mp_rbfn.planner.demo import DemoResult
from mp_rbfn.service.launch import ServerProcess, start_server

pytestmark = pytest.mark.skipif(
    not (REPO_MODELS_DIR / "mp-rbfn" / "1" / "model.onnx").exists(), reason="the default model is not in models/"
)


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    srv = start_server(REPO_MODELS_DIR)
    yield srv
    assert srv.stop() == 0


@pytest.fixture(scope="module")
def overtake(server: ServerProcess) -> DemoResult:
    return demo.run("overtake", "grpc", server.grpc_target, steps=120)


def test_overtake_passes_with_a_safe_distance_and_returns_to_its_lane(overtake: DemoResult) -> None:
    s = overtake.summary
    assert s["completed"], s["reason"]
    assert not s["collision"]
    assert s["min_distance_m"] > 1.0  # footprint to footprint, exact rectangles
    ego, obstacle = overtake.ego[-1], overtake.obstacles[-1, 0]
    assert ego[0] - obstacle[0] > 10.0  # ahead of the obstacle ...
    assert abs(ego[1]) < 0.5  # ... back in its own lane (centre y = 0)
    assert overtake.ego[:, 1].max() > 2.5  # it did use the left lane
    assert s["max_lat_acc_m_s2"] <= 4.9 * 1.05
    assert np.all(overtake.ego[:, 2] >= 0)
    assert len(overtake.service_s) == len(overtake.scoring_s) == 120
    assert np.all(overtake.service_s > 0) and np.all(overtake.scoring_s > 0)
    assert s["service_ms_p99"] >= s["service_ms_p50"] > 0
    assert s["dropped_median"] > 0  # feasible_only: the server dropped grid points before they travelled
    assert s["step_budget_ms"] == 100.0 and s["within_budget"] == (s["total_ms_p99"] <= 100.0)
    assert any(line.startswith("planning step p99") for line in overtake.summary_lines())


def test_junction_turns_left_past_the_curve(server: ServerProcess) -> None:
    result = demo.run("junction", "grpc", server.grpc_target, steps=100)
    s = result.summary
    assert s["completed"], s["reason"]
    final = result.ego[-1]
    assert final[1] > 12.0 + 5.0  # on the +y leg, past the arc (which ends at y = 12)
    assert abs(final[4] - np.pi / 2) < 0.2
    assert s["max_lat_acc_m_s2"] <= 4.9 * 1.05


def test_rest_gives_the_same_path_as_grpc(server: ServerProcess) -> None:
    over_grpc = demo.run("overtake", "grpc", server.grpc_target, steps=12)
    over_rest = demo.run("overtake", "rest", server.http_url, steps=12)
    np.testing.assert_allclose(over_rest.ego, over_grpc.ego, atol=1e-5)
    np.testing.assert_array_equal(over_rest.n_candidates, over_grpc.n_candidates)
    assert over_rest.transport == "rest"


def test_feasible_only_sends_only_candidates_worth_scoring(server: ServerProcess) -> None:
    from mp_rbfn.planner.planner import Planner
    from mp_rbfn.planner.scenarios import SCENARIOS
    from mp_rbfn.service.clients.grpc_client import GrpcClient

    for name in ("overtake", "junction"):
        sc = SCENARIOS[name]()
        with GrpcClient(server.grpc_target) as client, client.stream() as stream:
            planner = Planner(sc, stream)
            filtered, everything = planner.request(sc.start), planner.request(sc.start, feasible_only=False)
        assert filtered.dropped is not None and sum(filtered.dropped.values()) > 0
        assert len(filtered.trajectories) + sum(filtered.dropped.values()) == len(everything.trajectories)
        assert filtered.feasible.all() and (filtered.kinematic_violation <= 0.05).all()  # type: ignore[operator]


def test_figures_go_outside_the_tracked_files_by_default() -> None:
    from mp_rbfn.cli import build_parser

    args = build_parser().parse_args(["demo", "overtake"])
    assert args.out_dir == Path("runs/demo") and args.version is None
    root = Path(__file__).resolve().parents[2]
    ignored = subprocess.run(["git", "check-ignore", "-q", "runs/demo/overtake.png"], cwd=root)
    assert ignored.returncode == 0  # git ignores it: the demo never overwrites the shipped docs/img figures


def test_figures_are_written(overtake: DemoResult, tmp_path: Path) -> None:
    from PIL import Image

    from mp_rbfn.planner import plots

    png = plots.plot_still(overtake, tmp_path / "overtake.png")
    gif = plots.plot_animation(overtake, tmp_path / "overtake.gif")
    assert png.stat().st_size > 30_000
    assert 30_000 < gif.stat().st_size < 2_000_000
    with Image.open(gif) as im:
        assert im.format == "GIF" and 20 <= im.n_frames <= 60


def test_cli_prints_the_summary_and_exits_1_when_not_completed(
    server: ServerProcess, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    summary = tmp_path / "s.json"
    code = main(["demo", "junction", "--rest", server.http_url, "--steps", "3", "--no-figures", "--json", str(summary)])
    out = capsys.readouterr().out
    assert code == 1  # 0.3 s do not take it round the curve
    assert "maneuver completed: NO" in out and "transport rest" in out and "service" in out
    assert json.loads(summary.read_text())["steps"] == 3
    assert main(["demo", "junction", "--grpc", server.grpc_target, "--transport", "rest", "--steps", "1"]) == 2


def test_the_planner_imports_neither_torch_nor_casadi_nor_training() -> None:
    code = (
        "import sys, mp_rbfn.planner.demo, mp_rbfn.planner.plots, mp_rbfn.planner.cli, mp_rbfn.planner.costs; "
        "bad = [m for m in ('torch', 'casadi', 'training') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
