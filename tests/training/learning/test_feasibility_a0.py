"""The a0 variant's feasibility classifier (issue 25, item 2): labels of a generated a0 dataset, six fields wide;
a network that sees a0; its ONNX export, manifest and default name; and a server answering an a0 model's queries
with it. Real CasADi solves (a tiny dataset), real torch training (a few epochs), real onnxruntime and uvicorn."""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from mp_rbfn.kernel.contract import QUERY_FIELDS_A0, initial_gg_use
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.launch import start_server
from mp_rbfn.training.dataset.domain import end_pose_admissible, reach_a0
from mp_rbfn.training.dataset.generate import GeneratorSettings, generate
from mp_rbfn.training.dataset.offgrid import sample_queries
from mp_rbfn.training.learning.feasibility import ClassifierConfig, FeasibilityError
from mp_rbfn.training.learning.feasibility_artifact import (
    CLASSIFIER_JSON,
    CLASSIFIER_ONNX,
    load_offgrid,
    publish_classifier,
    train_and_write,
)
from mp_rbfn.training.learning.feasibility_labels import labelled_queries, mirrored
from tests.service.conftest import publish_small

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures"
CONFIG = ClassifierConfig(epochs=3, hidden=16, screened_draws=3000, synthetic_per_task=300, batch_size=1024)


@pytest.fixture(scope="module")
def a0_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("a0-data")
    settings = GeneratorSettings.for_preset("continuous", variant="a0", accel_count=2, v0_range=(7.9, 8.3),
                                            thetaf_range=(-0.2, 0.2), fraction=0.04)  # fmt: skip
    generate(out, settings, workers=1)
    return out


@pytest.fixture(scope="module")
def classifier_dir(a0_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("a0-classifier")
    train_and_write(a0_dataset, out, CONFIG)
    return out


def test_the_labels_of_an_a0_dataset_are_six_wide_and_keep_each_tasks_a0(a0_dataset: Path) -> None:
    data = labelled_queries(a0_dataset, CONFIG)
    assert data.fields == QUERY_FIELDS_A0 and data.queries.shape[1] == 6
    assert {"feasible", "boundary", "beyond_boundary", "screened"} <= {k for k, v in data.counts.items() if v > 0}
    for task in np.unique(data.task[data.task >= 0]):  # every query of a task starts from its (v0, delta0, a0)
        starts = data.queries[data.task == task, :3]
        np.testing.assert_array_equal(starts, np.broadcast_to(starts[0], starts.shape))
    beyond = data.queries[data.source == 2].astype(np.float64)
    radius = np.hypot(beyond[:, 3], beyond[:, 4])
    reach = np.array([reach_a0(float(v0), float(a0), PAPER) for v0, a0 in beyond[:, [0, 2]]])
    assert np.all(radius <= reach + 1e-3)  # drawn inside the a0-dependent annulus, not the paper's
    screened = data.queries[data.source == 3].astype(np.float64)
    assert len(screened) and not end_pose_admissible(screened, PAPER).any()
    flipped = mirrored(data.queries[:5])
    np.testing.assert_array_equal(flipped[:, [0, 2, 3]], data.queries[:5, [0, 2, 3]])  # v0, a0, xf unchanged
    np.testing.assert_array_equal(flipped[:, [1, 4, 5]], -data.queries[:5, [1, 4, 5]])


def test_the_a0_classifier_takes_six_fields_and_sees_a0(classifier_dir: Path, tmp_path: Path) -> None:
    import json

    manifest = json.loads((classifier_dir / CLASSIFIER_JSON).read_text())
    assert manifest["query_fields"] == list(QUERY_FIELDS_A0) and manifest["ocp_variant"] == "a0"
    assert manifest["io"]["input"]["shape"] == ["N", 6]
    session = ort.InferenceSession((classifier_dir / CLASSIFIER_ONNX).read_bytes(), providers=["CPUExecutionProvider"])
    q = np.tile(np.float32([8.0, 0.0, 0.0, 22.0, 0.0, 0.0]), (5, 1))
    q[:, 2] = np.linspace(-6.0, 2.5, 5)  # the same end pose from five initial accelerations
    p = session.run(["p_feasible"], {"queries": q})[0]
    assert p.shape == (5,) and np.ptp(p) > 0  # a0 moves p_feasible: the network reads it
    with pytest.raises(FeasibilityError, match="variant 'free-a0'"):
        load_offgrid(FIXTURES / "offgrid.npz", "paper", "a0")
    published = publish_classifier(classifier_dir, tmp_path / "models", None)
    assert published.name == "mp-rbfn-a0-feasibility" and published.manifest["query_fields"] == list(QUERY_FIELDS_A0)


def test_a_server_answers_an_a0_models_queries_with_its_a0_classifier(classifier_dir: Path, tmp_path: Path) -> None:
    models = tmp_path / "models"
    publish_small(models, seed=3, name="mp-rbfn-a0", variant="a0")
    publish_classifier(classifier_dir, models, None)
    session = ort.InferenceSession((classifier_dir / CLASSIFIER_ONNX).read_bytes(), providers=["CPUExecutionProvider"])
    q = sample_queries(200, seed=21, variant="a0")
    q = q[initial_gg_use(q[:, 0], q[:, 1], q[:, 2], PAPER) <= 1.0].astype(np.float32)[:40]
    srv = start_server(models, "--feasibility-model", "mp-rbfn-a0-feasibility", "--default-model", "mp-rbfn-a0")
    try:
        answer = httpx.post(f"{srv.http_url}/v1/trajectories", json={"queries": q.tolist()}, timeout=30).json()
    finally:
        assert srv.stop() == 0
    assert answer["feasibility"]["model"] == "mp-rbfn-a0-feasibility"
    p, want = np.asarray(answer["p_feasible"]), session.run(["p_feasible"], {"queries": q})[0]
    inside = np.asarray(answer["in_domain"])
    assert inside.any()
    np.testing.assert_allclose(p[inside], want[inside], atol=1e-6)  # its own probabilities where in the domain
