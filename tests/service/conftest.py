"""A small real model published into a temporary registry, and the real server started on loopback."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.service.launch import ServerProcess as Server
from mp_rbfn.service.launch import start_server

__all__ = [
    "CLASSIFIER", "MODEL", "Server", "publish_classifier_small", "publish_small", "sample_queries", "small_classifier",
    "small_model_onnx", "start_server",
]  # fmt: skip

MODEL = "mp-rbfn"


def small_model_onnx(seed: int, weight_std: float = 0.5, accelerations: bool = True, variant: str = "free-a0") -> bytes:
    """A 16-unit exact-boundary MP-RBFN with seeded random weights, exported to ONNX (no data needed).

    ``weight_std`` 0.5: trajectories far from any OCP solution (they break the constraints); 0: the boundary
    interpolation alone (kinematic_violation 0). ``accelerations``: the graph's second output (models published since
    the a0 variant have it); ``variant`` "a0": six query fields (v0, delta0, a0, xf, yf, thetaf)."""
    import torch

    from mp_rbfn.training.learning.export import export_onnx
    from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel

    torch.manual_seed(seed)
    model = TrajectoryModel(ModelConfig(latent=16, accelerations=accelerations, variant=variant))
    scale = {"v0": 10.0, "delta0": 0.5, "a0": 3.0, "xf": 30.0, "yf": 10.0, "thetaf": 1.0}
    with torch.no_grad():
        model.q_std.copy_(torch.tensor([scale[f] for f in model.fields]))
        for p in model.parameters():
            p.normal_(std=weight_std)
    return export_onnx(model)


def publish_small(
    models_dir: Path,
    seed: int,
    name: str = MODEL,
    test_metrics: dict[str, float] | None = None,
    weight_std: float = 0.5,
    vehicle: dict[str, object] | None = None,
    accelerations: bool = True,
    variant: str = "free-a0",
    interface: bool = True,
) -> int:
    """Publish a small random model; ``test_metrics``: its manifest's held-out metrics (what promote compares);
    ``vehicle``: its manifest's vehicle profile (None: none recorded, so ``paper``); ``accelerations``: the graph's
    second output; ``variant``: the OCP variant ("a0": six query fields); ``interface``: the manifest declares
    query_fields, ocp_variant, outputs and io as ``build_manifest`` writes them (False: a manifest from before)."""
    from mp_rbfn.kernel.contract import query_fields
    from mp_rbfn.service.registry import publish

    metrics = {"test": test_metrics} if test_metrics else {}
    manifest: dict[str, object] = {
        "architecture": {"architecture": "mp-rbfn", "latent": 16}, "time_grid_s": [], "state_order": [],
        "vehicle": vehicle or {}, "ocp_weights": {}, "training_data": {"seed": seed}, "metrics": metrics,
        "training_time_s": 0.0, "library_versions": {}, "input_domain": {"rule": "spec-annulus-v1"},
    }  # fmt: skip
    if interface:
        fields = list(query_fields(variant))
        outputs = ["trajectories", "accelerations"] if accelerations else ["trajectories"]
        shapes = {"trajectories": ["N", 31, 5], "accelerations": ["N", 31]}
        manifest |= {
            "query_fields": fields, "ocp_variant": variant, "outputs": outputs,
            "io": {"input": {"name": "queries", "dtype": "float32", "shape": ["N", len(fields)]},
                   "outputs": [{"name": o, "dtype": "float32", "shape": shapes[o]} for o in outputs]},
        }  # fmt: skip
    onnx_bytes = small_model_onnx(seed, weight_std, accelerations, variant)
    return publish(models_dir, name, onnx_bytes, manifest).version


@pytest.fixture(scope="session")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("models")
    publish_small(root, seed=1)
    return root


@pytest.fixture(scope="session")
def server(models_dir: Path) -> Iterator[Server]:
    srv = start_server(models_dir, "--max-queries", "50000", "--max-body-mb", "4")
    yield srv
    assert srv.stop() == 0


@pytest.fixture(scope="session")
def reference(models_dir: Path) -> object:
    """Bare onnxruntime on the published model: what every transport must reproduce."""
    import onnxruntime as ort

    session = ort.InferenceSession((models_dir / MODEL / "1" / "model.onnx").read_bytes())

    def run(queries: np.ndarray) -> np.ndarray:
        out: np.ndarray = session.run(None, {"queries": np.asarray(queries, dtype=np.float32)})[0]
        return out

    return run


def sample_queries(n: int, seed: int = 0, variant: str = "free-a0") -> np.ndarray:
    from mp_rbfn.training.learning.export import random_domain_queries

    return random_domain_queries(n, seed, variant=variant)


CLASSIFIER = "mp-rbfn-feasibility"


def small_classifier(seed: int) -> tuple[bytes, object]:
    """A seeded random 8-unit feasibility classifier exported to ONNX, and its network."""
    import torch

    from mp_rbfn.training.learning.feasibility_artifact import export_classifier
    from mp_rbfn.training.learning.feasibility_net import FeasibilityNet

    torch.manual_seed(seed)
    net = FeasibilityNet(hidden=8, layers=2)
    return export_classifier(net, sample_queries(200, seed)), net


def publish_classifier_small(models_dir: Path, seed: int, threshold: float | None = None, **metrics: float) -> int:
    """Publish a small random classifier; ``threshold`` None: the median p_feasible of random domain queries
    (so that about half of them count as feasible)."""
    import onnxruntime as ort

    from mp_rbfn.service.registry import publish

    onnx_bytes = small_classifier(seed)[0]
    if threshold is None:
        session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
        threshold = float(np.median(session.run(["p_feasible"], {"queries": sample_queries(4000, seed)})[0]))

    manifest = {
        "kind": "feasibility", "threshold": threshold, "architecture": {"architecture": "feasibility-mlp"},
        "time_grid_s": [], "state_order": [], "vehicle": {}, "ocp_weights": {}, "training_data": {"seed": seed},
        "metrics": {"test": metrics}, "training_time_s": 0.0, "library_versions": {}, "input_domain": {"rule": "any"},
    }  # fmt: skip
    return publish(models_dir, CLASSIFIER, onnx_bytes, manifest).version
