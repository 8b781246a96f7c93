"""Where a planning step goes, and the request cut to the road, against the real server (models/, the default model).

- ``Planner.road_ranges`` leaves out only candidates that the road check's first test rejects (every served
  trajectory ends at its query's end pose), so the planner chooses the same candidate with and without the cut;
- answers say the server's own time (REST ``Server-Timing``, the gRPC stream's ``server_time_s``), inside the round
  trip the client measures;
- ``mp-rbfn demo``'s summary holds every phase of ``planner.timing`` with p50 <= p99.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.cli import main
from mp_rbfn.kernel.contract import REPO_MODELS_DIR
from mp_rbfn.planner import demo
from mp_rbfn.planner.costs import CostWeights, evaluate
from mp_rbfn.planner.planner import Planner
from mp_rbfn.planner.scenarios import SCENARIOS, EgoState
from mp_rbfn.planner.timing import PHASES
from mp_rbfn.service.clients.grpc_client import GrpcClient
from mp_rbfn.service.clients.rest_client import RestClient
from mp_rbfn.service.launch import ServerProcess, start_server

pytestmark = pytest.mark.skipif(
    not (REPO_MODELS_DIR / "mp-rbfn" / "1" / "model.onnx").exists(), reason="the default model is not in models/"
)


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    srv = start_server(REPO_MODELS_DIR)
    yield srv
    assert srv.stop() == 0


def _states(name: str) -> list[EgoState]:
    """The scenario's start and states off the lane centre, turned and slower (where the cut differs)."""
    start = SCENARIOS[name]().start
    return [start, replace(start, y=start.y + 2.0, theta=0.15), replace(start, v=0.6 * start.v, theta=-0.2)]


@pytest.mark.parametrize("name", ["overtake", "junction"])
def test_the_road_cut_leaves_out_only_candidates_the_road_check_rejects(server: ServerProcess, name: str) -> None:
    sc = SCENARIOS[name]()
    lo, hi = sc.road
    with GrpcClient(server.grpc_target) as client, client.stream() as stream:
        planner = Planner(sc, stream)
        cut_somewhere = False
        for state in _states(name):
            whole, cut = planner.request(state, trim=False), planner.request(state, trim=True)
            whole_q, cut_q = (np.round(a.queries, 4) for a in (whole, cut))  # type: ignore[arg-type]
            kept = {tuple(q) for q in cut_q}
            assert kept <= {tuple(q) for q in whole_q}  # nothing new, the same lattice
            left_out = np.array([tuple(q) not in kept for q in whole_q])
            cut_somewhere |= bool(left_out.any())
            # every served trajectory ends at its query's end pose: the cut's test is the road check's first test
            end = whole.trajectories[:, -1, :2]
            np.testing.assert_allclose(end[left_out], _global(state, whole.queries[left_out, 2:4]), atol=1e-3)  # type: ignore[index]
            d = sc.reference.project(end[left_out].astype(np.float64)).d
            assert ((d < lo) | (d > hi)).all()
            # so the planner's choice is the same candidate
            a = evaluate(whole.trajectories, sc, 0.0, CostWeights())
            b = evaluate(cut.trajectories, sc, 0.0, CostWeights())
            assert a.feasible.sum() == b.feasible.sum()
            if a.feasible.any():
                best_whole, best_cut = whole.trajectories[np.argmin(a.total)], cut.trajectories[np.argmin(b.total)]
                np.testing.assert_array_equal(best_whole, best_cut)
        assert cut_somewhere


def _global(state: EgoState, xy: np.ndarray) -> np.ndarray:
    c, s = np.cos(state.theta), np.sin(state.theta)
    return np.column_stack([state.x + c * xy[:, 0] - s * xy[:, 1], state.y + s * xy[:, 0] + c * xy[:, 1]])


def test_a_drive_with_the_cut_is_the_drive_without_it(server: ServerProcess) -> None:
    """The same executed path over 40 steps of the overtake, with fewer candidates asked for."""
    runs = {}
    for trim in (True, False):
        sc = SCENARIOS["overtake"]()
        with GrpcClient(server.grpc_target) as client, client.stream() as stream:
            planner = Planner(sc, stream, trim_to_road=trim)
            state, path, asked = sc.start, [], 0
            for k in range(40):
                step, state, _ = planner.step(state, k * 0.1)
                path.append(step.executed)
                asked += len(step.candidates.trajectories)
        runs[trim] = (np.array(path), asked)
    np.testing.assert_array_equal(runs[True][0], runs[False][0])
    assert runs[True][1] < 0.8 * runs[False][1]


def test_answers_say_the_servers_own_time(server: ServerProcess) -> None:
    q = [[10.0, 0.0, 30.0, 2.0, 0.16]]
    with RestClient(server.http_url) as rest:
        for call in (lambda: rest.predict(q), lambda: rest.grid(12.0, feasible_only=True)):
            started = time.perf_counter()
            answer = call()
            assert answer.server_s is not None and 0.0 < answer.server_s < time.perf_counter() - started
    with GrpcClient(server.grpc_target) as client, client.stream() as stream:
        for call in (lambda: stream.predict(q), lambda: stream.grid(12.0, feasible_only=True)):
            started = time.perf_counter()
            answer = call()
            assert answer.server_s is not None and 0.0 < answer.server_s < time.perf_counter() - started
        assert client.predict(q).server_s is None  # unary answers do not carry it


def test_the_demo_reports_where_its_steps_go(server: ServerProcess, tmp_path: Path) -> None:
    summary = tmp_path / "s.json"
    assert main(["demo", "junction", "--grpc", server.grpc_target, "--steps", "12", "--no-figures",
                 "--json", str(summary)]) in (0, 1)  # fmt: skip
    phases = json.loads(summary.read_text())["phases_ms"]
    assert set(phases) == set(PHASES)
    for name in set(PHASES) - {"bridge"}:
        assert 0.0 < phases[name]["p50"] <= phases[name]["p99"], name
    assert phases["bridge"] == {"p50": 0.0, "p99": 0.0}  # no CommonRoad worker in the demo
    assert phases["server"]["p50"] < phases["service"]["p50"] < phases["planning"]["p50"] <= phases["step"]["p50"]
    result = demo.run("junction", "rest", server.http_url, steps=5)  # REST answers say the server's time too
    assert np.isfinite(result.step_times.phases()["server"]).all()
