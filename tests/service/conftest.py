"""A small real model published into a temporary registry, and the real server started on loopback."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.service.launch import ServerProcess as Server
from mp_rbfn.service.launch import start_server

__all__ = ["MODEL", "Server", "publish_small", "sample_queries", "small_model_onnx", "start_server"]

MODEL = "mp-rbfn"


def small_model_onnx(seed: int) -> bytes:
    """A 16-unit exact-boundary MP-RBFN with seeded random weights, exported to ONNX (no data needed)."""
    import torch

    from mp_rbfn.training.learning.export import export_onnx
    from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel

    torch.manual_seed(seed)
    model = TrajectoryModel(ModelConfig(latent=16))
    with torch.no_grad():
        model.q_std.copy_(torch.tensor([10.0, 0.5, 30.0, 10.0, 1.0]))
        for p in model.parameters():
            p.normal_(std=0.5)
    return export_onnx(model)


def publish_small(models_dir: Path, seed: int, name: str = MODEL) -> int:
    from mp_rbfn.service.registry import publish

    manifest = {
        "architecture": {"architecture": "mp-rbfn", "latent": 16}, "time_grid_s": [], "state_order": [],
        "vehicle": {}, "ocp_weights": {}, "training_data": {"seed": seed}, "metrics": {}, "training_time_s": 0.0,
        "library_versions": {}, "input_domain": {"rule": "spec-annulus-v1"},
    }  # fmt: skip
    return publish(models_dir, name, small_model_onnx(seed), manifest).version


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


def sample_queries(n: int, seed: int = 0) -> np.ndarray:
    from mp_rbfn.training.learning.export import random_domain_queries

    return random_domain_queries(n, seed)
