"""ONNX export (SPEC I/O: ``queries`` float32 [N, 5] -> ``trajectories`` float32 [N, 31, 5], N dynamic)
and the parity check against PyTorch that every export must pass before it is published."""

from __future__ import annotations

import io
import logging
import warnings

import numpy as np
import torch

from mp_rbfn.kernel.contract import (
    INPUT_NAME,
    N_NODES,
    OUTPUT_NAME,
    QUERY_FIELDS,
    STATE_ORDER,
    SamplingGrid,
    initial_steering_limit,
    r_max,
    r_min,
)
from mp_rbfn.kernel.errors import MpRbfnError
from mp_rbfn.training.learning.models import TrajectoryModel

log = logging.getLogger(__name__)

OPSET = 17
PARITY_QUERIES = 10_000
PARITY_TOLERANCE = 1e-4  # max abs difference in every state, SI units


class ExportError(MpRbfnError):
    """The exported graph is invalid or does not reproduce the PyTorch model."""


def export_onnx(model: TrajectoryModel) -> bytes:
    """The model as ONNX bytes (opset 17, dynamic batch), checked by ``onnx.checker``."""
    import onnx

    model.eval()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the legacy exporter is chosen on purpose
        torch.onnx.export(
            model,
            (torch.zeros(2, len(QUERY_FIELDS)),),
            buf,  # type: ignore[arg-type]  # file-like objects are accepted
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "N"}, OUTPUT_NAME: {0: "N"}},
            opset_version=OPSET,
            dynamo=False,  # the TorchScript exporter: no onnxscript dependency, a plain static graph
        )
    proto = onnx.load_from_string(buf.getvalue())
    # The exporter cannot see through the reshape to [-1, 31, 5]: state the static dims of the SPEC.
    (output,) = proto.graph.output
    dims = output.type.tensor_type.shape.dim
    dims[1].dim_value, dims[2].dim_value = N_NODES, len(STATE_ORDER)
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"onnx.checker rejects the export: {exc}") from None
    return proto.SerializeToString()


def random_domain_queries(n: int, seed: int = 0) -> np.ndarray:
    """n queries drawn uniformly in the SPEC domain: v0, admissible delta0, thetaf, (xf, yf) in the annulus."""
    grid = SamplingGrid()
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(grid.v0_min, grid.v0_max, n)
    # |delta0| up to the g-g limit at t = 0 (v0^2 tan(delta) / l <= a_lat) and the steering limit.
    d_max = initial_steering_limit(v0)
    delta0 = rng.uniform(-1.0, 1.0, n) * d_max
    radius = rng.uniform(r_min(v0), r_max(v0))
    bearing = rng.uniform(-0.8, 0.8, n)
    thetaf = rng.uniform(grid.thetaf_min, grid.thetaf_max, n)
    q = np.stack([v0, delta0, radius * np.cos(bearing), radius * np.sin(bearing), thetaf], axis=1)
    return q.astype(np.float32)


def check_parity(model: TrajectoryModel, onnx_bytes: bytes, n: int = PARITY_QUERIES, seed: int = 0) -> float:
    """Max abs difference onnxruntime vs PyTorch on n random in-domain queries; raises above the tolerance."""
    import onnxruntime as ort

    queries = random_domain_queries(n, seed)
    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    got = session.run([OUTPUT_NAME], {INPUT_NAME: queries})[0]
    with torch.no_grad():
        want = model(torch.from_numpy(queries)).numpy()
    if got.shape != want.shape:
        raise ExportError(f"ONNX output shape {list(got.shape)} differs from PyTorch's {list(want.shape)}")
    diff = float(np.abs(got.astype(np.float64) - want).max())
    if not diff <= PARITY_TOLERANCE:
        raise ExportError(f"ONNX and PyTorch differ by {diff:.2e} > {PARITY_TOLERANCE:.0e} on {n} queries")
    log.info("ONNX parity: max abs difference %.2e on %d queries", diff, n)
    return diff
