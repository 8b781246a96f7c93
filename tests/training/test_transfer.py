"""Starting a run from a published model's features (``--init-from VERSION_DIR``): the folded graph's features
reproduce the original's for every query, whatever statistics the new data has, and one head solve trains."""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from mp_rbfn.training.learning.config import TrainingError
from mp_rbfn.training.learning.data import Dataset
from mp_rbfn.training.learning.export import ACCELERATION_PARITY_TOLERANCE_M_S2, export_onnx, random_domain_queries
from mp_rbfn.training.learning.publish import manifest_input_domain, publish_run, run_vehicle
from mp_rbfn.training.learning.train import TrainConfig, Trainer, TrainResult

from .conftest import SMALL_MODEL


def test_the_transplanted_features_are_the_published_ones(
    trained_run: TrainResult, tiny_dataset: Dataset, tmp_path: Path
) -> None:
    version = tmp_path / "mp-rbfn" / "1"
    version.mkdir(parents=True)
    (version / "model.onnx").write_bytes(export_onnx(trained_run.model))
    # other data (fewer MPs, other statistics) and no epochs: the features come from the graph, the head is solved
    half = tiny_dataset.subset(np.arange(0, len(tiny_dataset), 2))
    config = TrainConfig(model=SMALL_MODEL, epochs=0, init_from=str(version), test_fraction=0.3)
    result = Trainer(half, config, tmp_path / "run").run()
    q = torch.as_tensor(random_domain_queries(500, seed=3))
    original, moved = trained_run.model, result.model
    assert not torch.allclose(original.q_mean, moved.q_mean)  # the statistics are this data's ...
    with torch.no_grad():
        raw_original = original.features((q - original.q_mean) / original.q_std)
        raw_moved = moved.features((q - moved.q_mean) / moved.q_std)
    torch.testing.assert_close(raw_moved, raw_original, atol=2e-4, rtol=1e-3)  # ... the features the graph's
    assert result.metrics["position_m"] < 1.0 and result.data_summary["init_from"]["features"] == "folded graph"


def test_a_graph_of_another_width_is_refused(trained_run: TrainResult, tiny_dataset: Dataset, tmp_path: Path) -> None:
    graph = tmp_path / "model.onnx"
    graph.write_bytes(export_onnx(trained_run.model))
    config = TrainConfig(model=replace(SMALL_MODEL, latent=32), epochs=0, init_from=str(graph))
    with pytest.raises(TrainingError, match="64 latent units"):
        Trainer(tiny_dataset, config, tmp_path / "run")


def test_a_paper_graph_starts_an_a0_model_with_an_a0_row(
    trained_run: TrainResult, tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    from mp_rbfn.training.dataset.generate import GeneratorSettings, generate

    data_dir = tmp_path_factory.mktemp("a0-data")
    generate(data_dir, GeneratorSettings.for_preset("continuous", variant="a0", accel_count=4, v0_range=(7.9, 8.3),
                                                    thetaf_range=(-0.2, 0.2), fraction=0.04), workers=1)  # fmt: skip
    a0_data = Dataset.load(data_dir)
    assert len(np.unique(a0_data.queries[:, 2])) >= 2  # tasks of more than one initial acceleration
    version = tmp_path / "mp-rbfn" / "1"
    version.mkdir(parents=True)
    (version / "model.onnx").write_bytes(export_onnx(trained_run.model))
    config = TrainConfig(model=replace(SMALL_MODEL, variant="a0"), epochs=0, init_from=str(version), test_fraction=0.3)
    result = Trainer(a0_data, config, tmp_path / "run").run()
    assert result.data_summary["init_from"]["a0_row_scale"] == config.a0_row_scale
    original, moved = trained_run.model, result.model
    q5 = torch.as_tensor(random_domain_queries(300, seed=4))
    q6 = torch.cat([q5[:, :2], torch.zeros(len(q5), 1), q5[:, 2:]], dim=1)  # the same queries with a0 = 0
    with torch.no_grad():
        raw_original = original.features((q5 - original.q_mean) / original.q_std)
        at_zero = moved.features((q6 - moved.q_mean) / moved.q_std)
        q6[:, 2] = 2.0
        at_two = moved.features((q6 - moved.q_mean) / moved.q_std)
    torch.testing.assert_close(at_zero, raw_original, atol=2e-4, rtol=1e-3)  # a0 = 0: the paper graph's features
    assert (at_two - at_zero).abs().max() > 0.05  # and a0 moves them
    np.testing.assert_allclose(result.model.outputs(torch.as_tensor(a0_data.queries[:5]))[:, 0, 5].detach(),
                               a0_data.queries[:5, 2], atol=1e-5)  # fmt: skip


def test_keep_head_adds_accelerations_to_a_published_model_and_keeps_its_trajectories(
    tiny_dataset: Dataset, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from tests.service.conftest import small_model_onnx

    version = tmp_path / "m" / "3"  # a published version of 16 units without the accelerations output
    version.mkdir(parents=True)
    graph = version / "model.onnx"
    graph.write_bytes(small_model_onnx(seed=7, weight_std=0.3, accelerations=False))
    domain = {"rule": "data-support-v1", "steering_support": {"v0_bin_m_s": 0.5}, "v0_m_s": [0.0, 28.0]}
    (version / "manifest.json").write_text(json.dumps({"input_domain": domain}))
    model = replace(SMALL_MODEL, latent=16)
    config = TrainConfig(model=model, epochs=0, init_from=str(graph), keep_head=True, test_fraction=0.3)
    result = Trainer(tiny_dataset, config, tmp_path / "run").run()
    assert result.data_summary["init_from"]["kept_head_max_gap"] < 1e-4
    # its trajectories are the version's, so is their domain (not the support of this small a(t) dataset)
    assert result.data_summary["init_from"]["input_domain"] == domain
    run = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert manifest_input_domain(run, run_vehicle(run)) == domain
    import onnxruntime as ort

    q = random_domain_queries(400, seed=5).astype(np.float32)
    theirs = ort.InferenceSession(graph.read_bytes()).run(["trajectories"], {"queries": q})[0]
    outputs = result.model.outputs(torch.from_numpy(q)).detach().numpy()
    np.testing.assert_allclose(outputs[..., :5], theirs, atol=1e-4)  # its trajectories are the graph's ...
    assert np.all(outputs[:, -1, 5] == 0.0) and np.ptp(outputs[..., 5]) > 0.1  # ... with an a(t) of its own
    learned = result.metrics["acceleration_m_s2"]
    free = Trainer(tiny_dataset, replace(config, keep_head=False), tmp_path / "free").run().metrics
    assert learned < 3 * free["acceleration_m_s2"] + 0.1  # the a(t) column is solved as in a free head
    with pytest.raises(TrainingError, match="--keep-head needs"):
        TrainConfig(model=model, epochs=2, init_from=str(graph), keep_head=True).validate()
    # published, it is the version's folded graph with this model's a(t) beside it (export.kept_head_graph): the
    # trajectories bit for bit, a(t) within its parity rule
    published = publish_run(tmp_path / "run", tmp_path / "registry", "m")
    assert published.manifest["io"]["graph"] == "folded" and published.manifest["outputs"] == [
        "trajectories",
        "accelerations",
    ]
    session = ort.InferenceSession(published.onnx_bytes)
    mine, mine_a = session.run(["trajectories", "accelerations"], {"queries": q})
    np.testing.assert_array_equal(mine, theirs)
    np.testing.assert_allclose(mine_a, outputs[..., 5], atol=ACCELERATION_PARITY_TOLERANCE_M_S2)
    # the graph it kept is gone (another one in its place): the run's own model is published, and the log says so
    graph.write_bytes(small_model_onnx(seed=8, weight_std=0.3, accelerations=False))
    with caplog.at_level(logging.WARNING):
        fallback = publish_run(tmp_path / "run", tmp_path / "registry", "m")
    assert fallback.version == published.version + 1 and "not there as it was" in caplog.text
    own = ort.InferenceSession(fallback.onnx_bytes).run(["trajectories"], {"queries": q})[0]
    np.testing.assert_allclose(own, outputs[..., :5], atol=1e-3)  # the run's model: the kept head within its gap


def test_the_kept_graph_is_found_by_its_path_and_checksum(tmp_path: Path) -> None:
    from mp_rbfn.training.learning.publish import kept_head_source
    from mp_rbfn.training.learning.train import file_hash
    from tests.service.conftest import small_model_onnx

    graph = tmp_path / "models" / "m" / "3" / "model.onnx"  # a registry, and a run that named its version relatively
    graph.parent.mkdir(parents=True)
    graph.write_bytes(small_model_onnx(seed=7, weight_std=0.3, accelerations=False))
    origin = {"path": "models/m/3", "sha256": file_hash(graph)}
    assert kept_head_source(origin, tmp_path / "models") == tmp_path / "models" / "m" / "3"
    moved = {**origin, "resolved_path": str(graph.parent)}  # recorded where it was: found from anywhere
    assert kept_head_source(moved, tmp_path / "elsewhere" / "models") == graph.parent
    assert kept_head_source({**origin, "sha256": "0" * 64}, tmp_path / "models") is None  # another graph there
