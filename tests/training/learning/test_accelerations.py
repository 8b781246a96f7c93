"""The accelerations output (SPEC "accelerations in the answer") and the a0 variant's six query fields, from the
model through the exported graph to the published manifest."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from mp_rbfn.kernel.contract import ACCELERATIONS_NAME, INPUT_NAME, OUTPUT_NAME, QUERY_FIELDS_A0
from mp_rbfn.service.registry import Registry
from mp_rbfn.training.learning.data import Dataset, mirrored
from mp_rbfn.training.learning.export import export_onnx, onnx_outputs, random_domain_queries, verified_export
from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel
from mp_rbfn.training.learning.publish import model_name_for, publish_run
from mp_rbfn.training.learning.train import TrainResult, predict_outputs


def _session_outputs(onnx_bytes: bytes, queries: np.ndarray) -> dict[str, np.ndarray]:
    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, {INPUT_NAME: queries.astype(np.float32)}), strict=True))


def test_the_trained_model_learns_the_ocp_accelerations(trained_run: TrainResult, tiny_dataset: Dataset) -> None:
    metrics = trained_run.metrics
    assert tiny_dataset.accelerations is not None
    # The head without features would answer a = 0 (the guess): the learned a(t) must be far closer to the OCP's.
    assert metrics["acceleration_m_s2"] < 0.3 * float(np.abs(tiny_dataset.accelerations).mean())
    assert metrics["acceleration_end_max_abs_m_s2"] == 0.0  # a(T) = 0 by construction
    assert metrics["acceleration_p99_m_s2"] >= metrics["acceleration_m_s2"]


def test_the_graph_outputs_accelerations_with_a_at_the_end_exactly_zero(trained_run: TrainResult) -> None:
    onnx_bytes, parity, graph = verified_export(trained_run.model)
    queries = random_domain_queries(500, seed=5)
    out = _session_outputs(onnx_bytes, queries)
    assert list(out) == [OUTPUT_NAME, ACCELERATIONS_NAME] and graph == "folded" and parity <= 1e-4
    assert out[OUTPUT_NAME].shape == (500, 31, 5) and out[ACCELERATIONS_NAME].shape == (500, 31)
    assert np.all(out[ACCELERATIONS_NAME][:, -1] == 0.0)
    torch_all = predict_outputs(trained_run.model, queries)
    np.testing.assert_allclose(out[ACCELERATIONS_NAME], torch_all[..., 5], atol=1e-4)
    np.testing.assert_allclose(out[OUTPUT_NAME], torch_all[..., :5], atol=1e-4)


def test_a_model_without_accelerations_has_the_one_output() -> None:
    model = TrajectoryModel(ModelConfig(latent=8, accelerations=False))
    assert model.n_outputs == 155
    assert list(_session_outputs(export_onnx(model), random_domain_queries(4))) == [OUTPUT_NAME]


@pytest.mark.parametrize("architecture", ["mp-rbfn", "mlp-tanh"])  # folded and traced graphs
def test_the_a0_variant_takes_six_fields_and_starts_at_a0_exactly(architecture: str) -> None:
    torch.manual_seed(0)
    model = TrajectoryModel(ModelConfig(architecture=architecture, latent=16, variant="a0"))  # type: ignore[arg-type]
    queries = random_domain_queries(300, seed=2, variant="a0")
    q = torch.from_numpy(queries)
    model.fit_statistics(q, model.guess(q) + 0.5 * torch.randn(300, 31, 6))
    with torch.no_grad():
        for p in model.head.parameters():
            p.normal_(std=0.5)  # any weights: the boundary conditions hold by construction
    assert model.fields == QUERY_FIELDS_A0 and queries.shape == (300, 6)
    out = _session_outputs(export_onnx(model), queries)
    acc = out[ACCELERATIONS_NAME]
    assert np.all(acc[:, 0] == queries[:, 2]) and np.all(acc[:, -1] == 0.0)  # a(0) = a0, a(T) = 0, float32-exact
    assert np.abs(acc[:, 1:-1] - queries[:, 2:3]).max() > 0.1  # the rest is learned, not the guess
    np.testing.assert_allclose(out[OUTPUT_NAME][:, 0, 2], queries[:, 0], atol=1e-5)  # v(0) = v0
    np.testing.assert_allclose(onnx_outputs(export_onnx(model), queries)[..., 5], acc)


def test_mirroring_a0_data_keeps_a0_and_a_and_flips_the_odd_fields() -> None:
    q = np.array([[10.0, 0.1, 1.5, 30.0, 2.0, 0.3]])
    traj = np.ones((1, 31, 5))
    acc = np.linspace(1.5, 0.0, 31)[None]
    both = mirrored(Dataset(q, traj, accelerations=acc))
    assert len(both) == 2 and both.variant == "a0"
    np.testing.assert_array_equal(both.queries[1], [10.0, -0.1, 1.5, 30.0, -2.0, -0.3])
    assert both.accelerations is not None
    np.testing.assert_array_equal(both.accelerations[1], acc[0])
    np.testing.assert_array_equal(both.trajectories[1, 0], [1.0, -1.0, 1.0, -1.0, -1.0])


def test_the_published_manifest_declares_fields_and_outputs(trained_run: TrainResult, tmp_path: Path) -> None:
    published = publish_run(trained_run.run_dir, tmp_path, "tiny")
    manifest = Registry(tmp_path).load("tiny", published.version).manifest
    assert manifest["outputs"] == [OUTPUT_NAME, ACCELERATIONS_NAME]
    assert manifest["query_fields"] == ["v0", "delta0", "xf", "yf", "thetaf"] and manifest["ocp_variant"] == "free-a0"
    assert [o["name"] for o in manifest["io"]["outputs"]] == [OUTPUT_NAME, ACCELERATIONS_NAME]
    assert manifest["metrics"]["test"]["acceleration_end_max_abs_m_s2"] == 0.0


def test_a0_models_have_their_spec_names() -> None:
    from mp_rbfn.kernel.vehicle import PAPER, built_in

    assert model_name_for(PAPER, "a0") == "mp-rbfn-a0" and model_name_for(PAPER) == "mp-rbfn"
    assert model_name_for(built_in("ford-escort"), "a0") == "mp-rbfn-a0-ford-escort"
