"""ONNX export: a valid graph with the SPEC's I/O, parity with PyTorch, and publishing a trained run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from mp_rbfn.kernel.contract import N_NODES
from mp_rbfn.service.registry import REQUIRED_MANIFEST_FIELDS, Registry
from mp_rbfn.training.learning.export import ExportError, check_parity, export_onnx, random_domain_queries
from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel
from mp_rbfn.training.learning.publish import publish_run
from mp_rbfn.training.learning.train import TrainResult, predict


@pytest.fixture(scope="module")
def onnx_bytes(trained_run: TrainResult) -> bytes:
    return export_onnx(trained_run.model)


def test_the_graph_has_the_spec_interface(onnx_bytes: bytes) -> None:
    proto = onnx.load_from_string(onnx_bytes)
    onnx.checker.check_model(proto, full_check=True)
    assert max(op.version for op in proto.opset_import if op.domain in ("", "ai.onnx")) >= 17
    (inp,), (out, acc) = proto.graph.input, proto.graph.output
    assert inp.name == "queries" and out.name == "trajectories" and acc.name == "accelerations"
    assert inp.type.tensor_type.elem_type == out.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    in_dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    out_dims = [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim]
    acc_dims = [d.dim_param or d.dim_value for d in acc.type.tensor_type.shape.dim]
    assert isinstance(in_dims[0], str) and in_dims[1:] == [5]
    assert isinstance(out_dims[0], str) and out_dims[1:] == [31, 5]
    assert acc_dims == out_dims[:2] and acc.type.tensor_type.elem_type == onnx.TensorProto.FLOAT


@pytest.mark.parametrize("n", [1, 777])
def test_any_batch_size_runs_and_matches_pytorch(onnx_bytes: bytes, trained_run: TrainResult, n: int) -> None:
    queries = random_domain_queries(n, seed=n)
    got = ort.InferenceSession(onnx_bytes).run(None, {"queries": queries})[0]
    assert got.shape == (n, 31, 5) and got.dtype == np.float32
    np.testing.assert_allclose(got, predict(trained_run.model, queries), atol=1e-4)


def test_parity_on_ten_thousand_queries_and_a_broken_export_is_caught(
    onnx_bytes: bytes, trained_run: TrainResult
) -> None:
    assert check_parity(trained_run.model, onnx_bytes) <= 1e-4
    altered = type(trained_run.model)(trained_run.model.config)
    altered.load_state_dict(trained_run.model.state_dict())
    with torch.no_grad():
        altered.head.bias.add_(1e-2)
    with pytest.raises(ExportError, match="differ"):
        check_parity(altered, onnx_bytes, n=100)


def test_publish_writes_consecutive_verified_versions(trained_run: TrainResult, tmp_path: Path) -> None:
    first = publish_run(trained_run.run_dir, tmp_path, "tiny")
    second = publish_run(trained_run.run_dir, tmp_path, "tiny")
    assert (first.version, second.version) == (1, 2)
    manifest = Registry(tmp_path).load("tiny", 1).manifest
    assert set(REQUIRED_MANIFEST_FIELDS) <= set(manifest)
    assert manifest["metrics"]["test"]["position_m"] == pytest.approx(trained_run.metrics["position_m"])
    assert manifest["training_data"]["size"] == trained_run.data_summary["size"]
    assert manifest["architecture"]["boundary"] == "exact" and manifest["io"]["input"]["name"] == "queries"
    assert manifest["io"]["graph"] == "folded" and manifest["metrics"]["onnx_parity_max_abs"] <= 1e-4
    assert manifest["library_versions"]["torch"] == torch.__version__
    json.dumps(manifest)  # plain JSON all the way down


def test_train_and_publish_from_the_command_line(tiny_dataset_dir: Path, tmp_path: Path) -> None:
    run = [sys.executable, "-m", "mp_rbfn.cli"]
    trained = subprocess.run(
        [*run, "train", "--data", str(tiny_dataset_dir), "--out", str(tmp_path / "run"), "--latent", "16",
         "--epochs", "1", "--no-progress", "--threads", "1"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    assert "position_m" in trained.stdout and (tmp_path / "run" / "model.pt").exists()
    published = subprocess.run(
        [*run, "publish", str(tmp_path / "run"), "--models-dir", str(tmp_path / "models")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert published.returncode == 0, published.stderr
    assert "published mp-rbfn version 1" in published.stdout
    assert Registry(tmp_path / "models").versions("mp-rbfn") == [1]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "--data", "/nonexistent", "--out", "x"], "holds no shards"),
        (["train", "--data", ".", "--out", "x", "--epochs", "0"], "epochs must be >= 1"),
        (["train", "--data", ".", "--out", "x", "--latent", "0"], "latent must be >= 1"),
        (["publish", "/nonexistent"], "train to the end first"),
    ],
)
def test_bad_arguments_get_a_clear_error(args: list[str], message: str, tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "mp_rbfn.cli", *args], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert done.returncode == 2 and message in done.stderr, done.stderr


def _random_model(kernel: str, boundary: str, seed: int = 0) -> TrajectoryModel:
    """An untrained MP-RBFN with data-fitted statistics and a random head (folding must not care)."""
    torch.manual_seed(seed)
    model = TrajectoryModel(ModelConfig(architecture="mp-rbfn", kernel=kernel, boundary=boundary, latent=64))  # type: ignore[arg-type]
    q = torch.from_numpy(random_domain_queries(2000, seed))
    model.fit_statistics(q, model.guess(q) + 0.3 * torch.randn(2000, 31, model.n_columns), seed)
    with torch.no_grad():
        model.head.weight.normal_(0.0, 0.05)
    return model.eval()


@pytest.mark.parametrize("kernel", ["gaussian", "inverse_quadratic", "inverse_multiquadric"])
@pytest.mark.parametrize("boundary", ["exact", "interp", "none"])
def test_the_folded_graph_computes_the_model_in_five_kernels(kernel: str, boundary: str) -> None:
    model = _random_model(kernel, boundary)
    graph = export_onnx(model)
    ops = [node.op_type for node in onnx.load_from_string(graph).graph.node]
    tail = ["Gemm", "Gemm", "Split", "Reshape"]  # g, the head, then the two outputs (trajectories, accelerations)
    assert ops[:2] == ["Gemm", "Mul"] and ops[-4:] == tail and len(ops) <= 9
    assert check_parity(model, graph, n=2000) <= 1e-4  # against the float64 model
    if boundary == "exact":  # the fixed samples are the boundary values exactly, not to within rounding
        q = random_domain_queries(500, seed=3)
        got = ort.InferenceSession(graph).run(None, {"queries": q})[0]
        np.testing.assert_array_equal(got[:, 0, 2], q[:, 0])  # v(0) = v0
        np.testing.assert_array_equal(got[:, 0, 3], q[:, 1])  # delta(0) = delta0
        np.testing.assert_array_equal(got[:, -1, 0], q[:, 2])  # x(T), y(T), theta(T)
        np.testing.assert_array_equal(got[:, -1, 1], q[:, 3])
        np.testing.assert_array_equal(got[:, -1, 4], q[:, 4])
        np.testing.assert_array_equal(got[:, 0, [0, 1, 4]], 0.0)


def test_the_baselines_are_traced_and_a_fold_that_fails_parity_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    from mp_rbfn.training.learning import export

    mlp = TrajectoryModel(ModelConfig(architecture="mlp-tanh", latent=32)).eval()
    assert export.verified_export(mlp)[2] == "traced"
    model = _random_model("gaussian", "exact")
    assert export.verified_export(model)[2] == "folded"
    real = export.folded_weights

    def off_by_a_millimetre(m: TrajectoryModel) -> dict[str, np.ndarray]:
        weights = real(m)
        weights["c"] = weights["c"] + np.float32(1e-3)
        return weights

    monkeypatch.setattr(export, "folded_weights", off_by_a_millimetre)
    graph, parity, kind = export.verified_export(model)
    assert kind == "traced" and parity <= 1e-4
    assert [n.op_type for n in onnx.load_from_string(graph).graph.node] != [
        "Gemm",
        "Mul",
        "Neg",
        "Exp",
        "Gemm",
        "Gemm",
        "Reshape",
    ]


def test_parity_is_held_to_the_float32_floor_where_that_is_above_the_tolerance(
    trained_run: TrainResult, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mp_rbfn.training.learning import export

    onnx_bytes = export_onnx(trained_run.model)
    diff = check_parity(trained_run.model, onnx_bytes, n=2000)
    # A tolerance below what float32 can do: PyTorch's own float32 evaluation sets the bar instead ...
    monkeypatch.setattr(export, "PARITY_TOLERANCE", diff / 100)
    monkeypatch.setattr(export, "PARITY_FLOAT32_MARGIN", 10.0)
    assert check_parity(trained_run.model, onnx_bytes, n=2000) == diff
    # ... and a graph further off than that margin is still refused.
    monkeypatch.setattr(export, "PARITY_FLOAT32_MARGIN", 1e-3)
    with pytest.raises(ExportError, match="own float32 difference"):
        check_parity(trained_run.model, onnx_bytes, n=2000)


def test_the_accelerations_are_held_to_their_own_rule() -> None:
    """a(t) [m/s^2] is not a state: max(1e-3 m/s^2, 1.5x PyTorch's float32 difference), whatever the states do."""
    from mp_rbfn.training.learning.export import ACCELERATION_PARITY_TOLERANCE_M_S2, acceleration_parity

    rng = np.random.default_rng(0)
    want = rng.normal(size=(20, 31, 6))
    near, off = want.copy(), want.copy()
    near[..., 5] += 0.5 * ACCELERATION_PARITY_TOLERANCE_M_S2
    near[..., :5] += 1.0  # the states are check_parity's, not this rule's
    off[..., 5] += 2.0 * ACCELERATION_PARITY_TOLERANCE_M_S2
    assert acceleration_parity(near, want, want) == pytest.approx(0.5 * ACCELERATION_PARITY_TOLERANCE_M_S2)
    with pytest.raises(ExportError, match="a\\(t\\) differs from the model's"):
        acceleration_parity(off, want, want)
    # where PyTorch's own float32 a(t) is further off, the bar is 1.5x that
    assert acceleration_parity(off, want, want + 1.5 * ACCELERATION_PARITY_TOLERANCE_M_S2) > 0


def test_check_parity_refuses_a_graph_whose_accelerations_alone_are_off(trained_run: TrainResult) -> None:
    from onnx import numpy_helper

    from mp_rbfn.training.learning.export import ACCELERATION_PARITY_TOLERANCE_M_S2

    proto = onnx.load_from_string(export_onnx(trained_run.model))
    (c,) = [t for t in proto.graph.initializer if t.name == "c"]
    offset = numpy_helper.to_array(c).copy()
    offset[N_NODES * 5 : -1] += 10 * ACCELERATION_PARITY_TOLERANCE_M_S2  # a(t) inside the horizon, the states intact
    c.CopyFrom(numpy_helper.from_array(offset, "c"))
    with pytest.raises(ExportError, match="a\\(t\\) differs from the model's"):
        check_parity(trained_run.model, proto.SerializeToString(), n=500)
