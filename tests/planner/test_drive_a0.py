"""Issue 25, item 5: ``mp-rbfn drive --model mp-rbfn-a0`` carries the car's acceleration from plan to plan.

The shipped a0-variant model with its own classifier drives both shared CommonRoad scenarios: the planner learns
from the service that the model takes a0, every plan starts at the car's acceleration, and the driven longitudinal
jerk (finite differences of the written v at 0.1 s) stays inside the OCP's own bound of 10 m/s^3 with an RMS of at
most 2 m/s^3 (the paper's variant: 11.6-36 m/s^3 max, 3.1-6.0 RMS on the same scenarios, docs/commonroad.md),
each reaching its goal collision-free with a valid solution.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from mp_rbfn.kernel.contract import REPO_MODELS_DIR
from mp_rbfn.planner.commonroad.bridge import CommonRoadWorker
from mp_rbfn.planner.commonroad.drive import drive
from mp_rbfn.service.launch import ServerProcess, start_server

from .test_commonroad_drive import JUNCTION, OVERTAKE, assert_solved
from .test_commonroad_drive import pytestmark as commonroad_skips

A0_MODEL = "mp-rbfn-a0"
J_LONG_MAX_M_S3, RMS_JERK_GOAL_M_S3 = 10.0, 2.0  # the OCP's jerk bound; issue 25's RMS goal

pytestmark = [
    *commonroad_skips,
    pytest.mark.skipif(not (REPO_MODELS_DIR / A0_MODEL / "1" / "model.onnx").exists(), reason="no a0 model"),
]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    root = tmp_path_factory.mktemp("a0-registry")
    shutil.copytree(REPO_MODELS_DIR / "mp-rbfn" / "3", root / "mp-rbfn" / "1")
    for name in (A0_MODEL, f"{A0_MODEL}-feasibility"):
        shutil.copytree(REPO_MODELS_DIR / name, root / name, ignore=shutil.ignore_patterns(".publish.lock"))
    srv = start_server(root)
    yield srv
    assert srv.stop() == 0


@pytest.mark.parametrize("scenario", [OVERTAKE, JUNCTION], ids=["overtake", "junction"])
def test_the_a0_model_drives_without_acceleration_jumps(server: ServerProcess, tmp_path: Path, scenario: Path) -> None:
    with CommonRoadWorker() as worker:
        result = drive(scenario, "grpc", server.grpc_target, tmp_path, worker, model=A0_MODEL)
    assert result.model == A0_MODEL and result.initial_acceleration  # from the service's metadata: it takes a0
    assert_solved(result)
    motion = result.motion()
    assert motion.max_jerk_m_s3 <= J_LONG_MAX_M_S3, motion
    assert motion.rms_jerk_m_s3 <= RMS_JERK_GOAL_M_S3, motion
