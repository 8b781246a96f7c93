"""The planner carries the car's acceleration (issue 25, item 5): with an a0-variant model every request sends the
state's a as a0, every candidate starts at it, and the next state's a is the executed plan's at t = 0.1 s; the demo
reports the driven jerk. A real server on loopback with a small exact-boundary a0 model (its a(0) = a0 by
construction, whatever its weights) and a paper-variant one."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.kernel.contract import initial_acceleration_range
from mp_rbfn.planner import demo
from mp_rbfn.planner.motion import motion_figures
from mp_rbfn.planner.planner import STEP_S, Planner, clamp_state
from mp_rbfn.planner.scenarios import SCENARIOS
from mp_rbfn.service.clients.rest_client import RestClient
from mp_rbfn.service.launch import ServerProcess, start_server
from tests.service.conftest import publish_small

A0_MODEL, PAPER_MODEL = "mp-rbfn-a0", "mp-rbfn"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    root: Path = tmp_path_factory.mktemp("a0-planner")
    publish_small(root, seed=1, name=PAPER_MODEL, weight_std=0.0)
    publish_small(root, seed=2, name=A0_MODEL, variant="a0", weight_std=0.0)
    srv = start_server(root)
    yield srv
    assert srv.stop() == 0


def test_the_planner_learns_from_the_service_whether_its_model_takes_a0(server: ServerProcess) -> None:
    for transport, target in (("rest", server.http_url), ("grpc", server.grpc_target)):
        a0 = demo.model_interface(transport, target, A0_MODEL)
        paper = demo.model_interface(transport, target, PAPER_MODEL)
        assert a0.initial_acceleration and "accelerations" in a0.outputs, transport
        assert not paper.initial_acceleration and paper.query_fields == ("v0", "delta0", "xf", "yf", "thetaf")


def test_each_plan_starts_at_the_cars_acceleration_and_hands_on_its_own(server: ServerProcess) -> None:
    sc = SCENARIOS["overtake"]()
    with RestClient(server.http_url) as client:
        planner = Planner(sc, client, model=A0_MODEL, initial_acceleration=True)
        state = replace(sc.start, a=1.25)
        for k in range(4):
            step, nxt, _ = planner.step(state, k * STEP_S)
            answer = step.candidates
            assert answer.accelerations is not None and len(answer.trajectories)
            np.testing.assert_allclose(answer.accelerations[:, 0], state.a, atol=1e-6)  # a(0) = a0 on every one
            assert step.executed_a is not None and step.executed_a[0] == pytest.approx(state.a, abs=1e-6)
            assert nxt.a == pytest.approx(float(step.executed_a[1]), abs=1e-6)  # the plan's a at t = 0.1 s
            state = nxt


def test_an_acceleration_outside_the_ellipse_is_clamped_for_an_a0_model_only() -> None:
    sc = SCENARIOS["overtake"]()
    fast = replace(sc.start, v=20.0, delta=0.0, a=9.0)  # more than the powertrain gives at 20 m/s
    clamped, changed = clamp_state(fast, sc.vehicle, with_a0=True)
    lo, hi = initial_acceleration_range(20.0, 0.0, sc.vehicle)
    assert changed and lo < clamped.a < hi and clamped.a == pytest.approx(0.99 * float(hi))
    assert clamp_state(fast, sc.vehicle) == (fast, False)  # a is not the paper model's business


def test_the_demo_reports_the_driven_jerk_and_carries_a0(server: ServerProcess) -> None:
    result = demo.run("overtake", "grpc", server.grpc_target, steps=8, model=A0_MODEL)
    s = result.summary
    assert s["initial_acceleration"] is True and result.model == A0_MODEL
    want = motion_figures(result.ego[:, 2], result.ego[:, 3], STEP_S, result.scenario.vehicle.wheelbase_m)
    assert s["max_jerk_m_s3"] == pytest.approx(want.max_jerk_m_s3)
    assert s["rms_jerk_m_s3"] == pytest.approx(want.rms_jerk_m_s3)
    assert s["max_accel_step_m_s2"] == pytest.approx(want.max_accel_step_m_s2)
    assert any("driven longitudinal jerk" in line for line in result.summary_lines())
