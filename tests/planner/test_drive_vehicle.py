"""``mp-rbfn drive --model``: the planner and the CommonRoad ego follow the called model's vehicle profile.

The model is the shipped ``mp-rbfn-ford-escort`` (trained on the Ford's OCP solutions) with its own classifier,
beside the paper's: both shared scenarios are driven with it by a Ford Escort (the profile from the service's
metadata, the Ford's limits in the planner, KS vehicle type 1) to a KS1 solution that CommonRoad's checker accepts.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from mp_rbfn.kernel.contract import REPO_MODELS_DIR
from mp_rbfn.kernel.vehicle import built_in, of_manifest
from mp_rbfn.planner.commonroad.bridge import CommonRoadWorker
from mp_rbfn.planner.commonroad.drive import drive
from mp_rbfn.service.launch import ServerProcess, start_server

from .test_commonroad_drive import JUNCTION, OVERTAKE, assert_solved, pytestmark  # noqa: F401  (the same skips)

FORD = built_in("ford-escort")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    root = tmp_path_factory.mktemp("ford-registry")
    shutil.copytree(REPO_MODELS_DIR / "mp-rbfn" / "3", root / "mp-rbfn" / "1")
    for name in ("mp-rbfn-ford-escort", "mp-rbfn-ford-escort-feasibility"):
        shutil.copytree(REPO_MODELS_DIR / name, root / name, ignore=shutil.ignore_patterns(".publish.lock"))
    srv = start_server(root)
    yield srv
    assert srv.stop() == 0


def test_the_shipped_ford_model_is_the_fords_with_its_own_classifier() -> None:
    manifest = json.loads((REPO_MODELS_DIR / "mp-rbfn-ford-escort" / "1" / "manifest.json").read_text())
    assert built_in("ford-escort").same_vehicle(of_manifest(manifest))
    assert manifest["feasibility"]["model"] == "mp-rbfn-ford-escort-feasibility"
    assert manifest["outputs"] == ["trajectories", "accelerations"]


@pytest.mark.parametrize("scenario", [OVERTAKE, JUNCTION], ids=["overtake", "junction"])
def test_a_ford_model_drives_a_ford_escort(server: ServerProcess, tmp_path: Path, scenario: Path) -> None:
    with CommonRoadWorker() as worker:
        result = drive(scenario, "grpc", server.grpc_target, tmp_path, worker, model="mp-rbfn-ford-escort")
    assert result.model == "mp-rbfn-ford-escort"
    assert result.problem.scenario.vehicle == FORD  # the planner's limits, from the service's metadata
    ks = result.problem.vehicle  # the CommonRoad ego: vehicle type 1
    assert (ks.length_m, ks.width_m, round(ks.wheelbase_m, 5)) == (4.298, 1.674, 2.39268)
    assert abs(result.ks[:, 2]).max() <= FORD.delta_max_rad + 1e-6  # never steered beyond the Ford's limit
    assert "KS1" in Path(result.check["solution_path"]).name
    assert_solved(result)


def test_the_demo_plans_with_the_called_models_vehicle(server: ServerProcess) -> None:
    from mp_rbfn.planner import demo

    result = demo.run("overtake", "rest", server.http_url, steps=5, model="mp-rbfn-ford-escort")
    assert result.model == "mp-rbfn-ford-escort" and result.scenario.vehicle == FORD
    ego = result.scenario.ego_footprint
    assert (ego.length_m, ego.width_m, ego.rear_axle_to_centre_m) == (4.298, 1.674, FORD.wheelbase_m / 2)
    paper = demo.run("overtake", "rest", server.http_url, steps=2)
    assert paper.model == "mp-rbfn" and paper.scenario.vehicle.name == "paper"
