"""The exact-boundary MP-RBFN meets the boundary conditions exactly through ONNX for any weights and any in-domain
query (``models.py``: y = g(q) + e(t) r with e = 0 where a state is fixed), checked with hypothesis on random
networks exported by the real exporter and run by onnxruntime."""

from __future__ import annotations

import functools

import numpy as np
import onnxruntime as ort
from hypothesis import given, settings
from hypothesis import strategies as st

from mp_rbfn.kernel.contract import initial_steering_limit, r_max, r_min
from mp_rbfn.kernel.vehicle import PAPER


@functools.cache
def session(seed: int, weight_std: float, latent: int, architecture: str) -> ort.InferenceSession:
    import torch

    from mp_rbfn.training.learning.export import export_onnx
    from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel

    torch.manual_seed(seed)
    model = TrajectoryModel(ModelConfig(architecture=architecture, latent=latent))
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(std=weight_std)
        model.out_scale.uniform_(0.1, 100.0)
        model.out_mean.normal_(std=10.0)
        model.q_std.copy_(torch.tensor([10.0, 0.5, 30.0, 10.0, 1.0]))
    return ort.InferenceSession(export_onnx(model), providers=["CPUExecutionProvider"])


@st.composite
def in_domain_queries(draw: st.DrawFn) -> np.ndarray:
    n = draw(st.integers(1, 16))
    rows = []
    for _ in range(n):
        v0 = draw(st.floats(0.0, 28.0, width=32))
        delta0 = draw(st.floats(-1.0, 1.0)) * float(initial_steering_limit(v0, vehicle=PAPER))
        radius = draw(st.floats(float(r_min(v0, vehicle=PAPER)), float(r_max(v0, vehicle=PAPER))))
        bearing = draw(st.floats(-np.pi, np.pi))
        thetaf = draw(st.floats(-1.6, 1.6))
        rows.append([v0, delta0, radius * np.cos(bearing), radius * np.sin(bearing), thetaf])
    return np.asarray(rows, dtype=np.float32)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 3),
    weight_std=st.sampled_from([0.0, 0.5, 3.0]),
    latent=st.sampled_from([4, 16]),
    architecture=st.sampled_from(["mp-rbfn", "rbfn"]),
    queries=in_domain_queries(),
)
def test_boundary_conditions_hold_exactly_for_any_weights(
    seed: int, weight_std: float, latent: int, architecture: str, queries: np.ndarray
) -> None:
    out = session(seed, weight_std, latent, architecture).run(None, {"queries": queries})[0]
    assert out.shape == (len(queries), 31, 5) and out.dtype == np.float32
    v0, delta0, xf, yf, thetaf = queries.T
    zero = np.zeros(len(queries), np.float32)
    # t = 0: x = y = theta = 0, v = v0, delta = delta0; t = T: x = xf, y = yf, delta = 0, theta = thetaf (bit for bit)
    np.testing.assert_array_equal(out[:, 0], np.stack([zero, zero, v0, delta0, zero], axis=1))
    np.testing.assert_array_equal(out[:, -1, [0, 1, 3, 4]], np.stack([xf, yf, zero, thetaf], axis=1))
    # and the learned part is not trivially zero in between (so the test can tell exactness from a flat model)
    if weight_std > 0:
        guess_x = xf[:, None] * np.linspace(0, 1, 31, dtype=np.float32)[None, :]
        assert np.abs(out[:, 1:-1, 0] - guess_x[:, 1:-1]).max() > 1e-3
