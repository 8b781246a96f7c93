"""The fast variant (issue 15, item 2): MP-RBFN's folded graph with a low-rank head (and the quadratic front),
run by real onnxruntime sessions against the fp32 folded graph, and published with its error in the manifest."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from mp_rbfn.service.registry import Registry
from mp_rbfn.training.learning.export import ExportError, checked_bytes, export_onnx, random_domain_queries
from mp_rbfn.training.learning.fast_export import ADDED_TOLERANCE_M, Front, fast_graph, verified_fast_export
from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel
from mp_rbfn.training.learning.publish import publish_run
from mp_rbfn.training.learning.train import TrainResult


def _run(onnx_bytes: bytes, q: np.ndarray) -> np.ndarray:
    out: np.ndarray = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"]).run(None, {"queries": q})[0]
    return out


def _added_position_m(got: np.ndarray, want: np.ndarray) -> float:
    """Mean over queries of the mean position difference [m] (the issue's "added error")."""
    return float(np.hypot(got[..., 0] - want[..., 0], got[..., 1] - want[..., 1]).mean())


@pytest.mark.parametrize("front", ["quadratic", "served"])
def test_the_low_rank_head_stays_within_the_bound_of_the_fp32_graph(trained_run: TrainResult, front: Front) -> None:
    model = trained_run.model
    q = random_domain_queries(3000, seed=5)
    fp32 = _run(export_onnx(model), q)
    fast = checked_bytes(fast_graph(model, rank=16, front=front))
    ops = [node.op_type for node in onnx.load_from_string(fast).graph.node]
    assert ops[-4:] == ["MatMul", "Gemm", "Split", "Reshape"]
    assert ("Neg" not in ops) == (front == "quadratic")  # the quadratic front's MatMul gives -r2 directly
    got = _run(fast, q)
    assert _added_position_m(got, fp32) <= ADDED_TOLERANCE_M
    # The samples the boundary conditions fix are g(q) exactly, as in the fp32 graph.
    np.testing.assert_array_equal(got[:, 0, 2], q[:, 0])
    np.testing.assert_array_equal(got[:, -1, 0], q[:, 2])
    np.testing.assert_array_equal(got[:, -1, 1], q[:, 3])
    # More rank, less error; at full rank the factorisation is W itself (float32 rounding only).
    ranks = (4, 16, model.n_outputs)
    errors = [_added_position_m(_run(checked_bytes(fast_graph(model, r, front)), q), fp32) for r in ranks]
    assert errors[0] >= errors[1] >= errors[2] and errors[2] < 1e-4


@pytest.mark.parametrize("kernel", ["gaussian", "inverse_quadratic", "inverse_multiquadric"])
def test_the_quadratic_front_computes_every_kernel(kernel: str) -> None:
    torch.manual_seed(0)
    config = ModelConfig(architecture="mp-rbfn", kernel=kernel, boundary="exact", latent=64)  # type: ignore[arg-type]
    model = TrajectoryModel(config)
    q = torch.from_numpy(random_domain_queries(2000, 0))
    model.fit_statistics(q, model.guess(q) + 0.3 * torch.randn(2000, 31, model.n_columns), 0)
    model.eval()
    queries = random_domain_queries(1000, seed=2)
    with torch.no_grad():
        want = model.double()(torch.from_numpy(queries).double()).numpy()
    model.float()
    got = _run(checked_bytes(fast_graph(model, rank=155, front="quadratic")), queries)  # full rank: the front only
    assert np.abs(got - want).max() <= 1e-4


def test_publish_with_a_head_rank_records_the_variant(trained_run: TrainResult, tmp_path: Path) -> None:
    published = publish_run(trained_run.run_dir, tmp_path, "tiny-fast", head_rank=16)
    manifest = Registry(tmp_path).load("tiny-fast", published.version).manifest
    assert manifest["io"]["graph"] == "folded-lowrank"
    variant = manifest["variant"]
    assert variant["head_rank"] == 16 and variant["front"] == "quadratic"
    assert variant["added_vs_float64_model"]["position_mean_m"] <= ADDED_TOLERANCE_M
    assert manifest["metrics"]["onnx_parity_max_abs"] == variant["added_vs_float64_model"]["max_abs"]


def test_a_rank_that_adds_too_much_error_is_refused(trained_run: TrainResult) -> None:
    from mp_rbfn.training.learning import fast_export

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(fast_export, "ADDED_TOLERANCE_M", 0.0)
        with pytest.raises(ExportError, match="mean position error"):
            verified_fast_export(trained_run.model, rank=1)
