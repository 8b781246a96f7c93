"""A small real model published into a temporary registry, and the real server started on loopback."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

MODEL = "mp-rbfn"
_READY = re.compile(r"serving REST on http://([\d.]+):(\d+) and gRPC on ([\d.]+):(\d+)")


def small_model_onnx(seed: int) -> bytes:
    """A 16-unit exact-boundary MP-RBFN with seeded random weights, exported to ONNX (no data needed)."""
    import torch

    from training.export import export_onnx
    from training.models import ModelConfig, TrajectoryModel

    torch.manual_seed(seed)
    model = TrajectoryModel(ModelConfig(latent=16))
    with torch.no_grad():
        model.q_std.copy_(torch.tensor([10.0, 0.5, 30.0, 10.0, 1.0]))
        for p in model.parameters():
            p.normal_(std=0.5)
    return export_onnx(model)


def publish_small(models_dir: Path, seed: int, name: str = MODEL) -> int:
    from service.registry import publish

    manifest = {
        "architecture": {"architecture": "mp-rbfn", "latent": 16}, "time_grid_s": [], "state_order": [],
        "vehicle": {}, "ocp_weights": {}, "training_data": {"seed": seed}, "metrics": {}, "training_time_s": 0.0,
        "library_versions": {}, "input_domain": {"rule": "spec-annulus-v1"},
    }  # fmt: skip
    return publish(models_dir, name, small_model_onnx(seed), manifest).version


@dataclass
class Server:
    proc: subprocess.Popen[str]
    http_url: str
    grpc_target: str
    log: list[str] = field(default_factory=list)

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout)

    def log_text(self) -> str:
        return "".join(self.log)


def start_server(models_dir: Path, *extra: str) -> Server:
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "serve", "--models-dir", str(models_dir), "--host", "127.0.0.1",
           "--http-port", "0", "--grpc-port", "0", "--threads", "1", "--poll-interval-s", "0.2", *extra]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    lines: list[str] = []
    found: list[re.Match[str]] = []

    def pump() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if not found and (m := _READY.search(line)):
                found.append(m)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + 60
    while not found:
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError("server did not start:\n" + "".join(lines))
        time.sleep(0.05)
    m = found[0]
    return Server(proc, f"http://{m[1]}:{m[2]}", f"{m[3]}:{m[4]}", lines)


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
    from training.export import random_domain_queries

    return random_domain_queries(n, seed)
