"""ONNX export (SPEC I/O: ``queries`` float32 [N, 5] -> ``trajectories`` float32 [N, 31, 5], N dynamic)
and the parity check against PyTorch that every export must pass before it is published.

MP-RBFN (the served architecture) is exported as a *folded* graph built here, not traced: every fixed
affine step is folded into the weights in float64 at export, so the graph is five kernels,

    d    = q A + a                 Gemm   [N, 5] x [5, K]     input scaling, latent map Z, centres, eps
    phi  = rho(d * d)              Mul + the kernel's element-wise tail (gaussian: Neg, Exp)
    g    = q G + c                 Gemm   [N, 5] x [5, 155]   eq. 14's interpolation g(q), output offsets
    out  = phi W + g               Gemm   [N, K] x [K, 155]   head, output scale, feature mean, envelope e(t)
    out -> [N, 31, 5]              Reshape

against the traced graph's 59 nodes (32 of them computing: Mul x9, Sub x3, Exp x2, Add x2, Div, MatMul, Neg, Gemm,
slices and a Concat), many a pass over [N, K] or [N, 155] (docs/benchmarks.md, "Bare inference"). Where the
boundary conditions fix a sample (e(t) = 0) the column of W is exactly zero, so that sample is g(q)
exactly, as in the traced graph. The other architectures (the paper's baselines) are traced.
"""

from __future__ import annotations

import copy
import io
import logging
import warnings
from collections.abc import Sequence
from typing import Any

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
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.training.learning.models import LatentRbfLayer, TrajectoryModel

log = logging.getLogger(__name__)

OPSET = 17
PARITY_QUERIES = 10_000
PARITY_TOLERANCE = 1e-4  # max abs difference in every state, SI units
# A head with small ridge amplifies float32 rounding: PyTorch's own float32 evaluation then strays past 1e-4 too.
# The export is held to that float32 floor with this margin rather than refusing a model float32 cannot do better.
PARITY_FLOAT32_MARGIN = 1.5


class ExportError(MpRbfnError):
    """The exported graph is invalid or does not reproduce the PyTorch model."""


def export_onnx(model: TrajectoryModel) -> bytes:
    """The model as ONNX bytes (opset 17, dynamic batch), checked by ``onnx.checker``: MP-RBFN folded, the
    other architectures traced."""
    model.eval()
    return checked_bytes(folded_graph(model) if model.config.architecture == "mp-rbfn" else traced_graph(model))


def checked_bytes(proto: Any) -> bytes:
    """An ``onnx.ModelProto`` as bytes, once ``onnx.checker`` (full check) accepts it."""
    import onnx

    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"onnx.checker rejects the export: {exc}") from None
    return proto.SerializeToString()


def traced_graph(model: TrajectoryModel) -> Any:
    """The TorchScript exporter's graph of any architecture (an ``onnx.ModelProto``)."""
    import onnx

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
    return proto


# The element-wise tail of each kernel, rho as a function of r2 = (eps r)^2 (models.rbf): ONNX ops applied
# in order to r2; "one" is the constant 1.
_KERNEL_TAIL: dict[str, list[tuple[str, list[str]]]] = {
    "gaussian": [("Neg", []), ("Exp", [])],  # exp(-r2)
    "inverse_quadratic": [("Add", ["one"]), ("Reciprocal", [])],  # 1 / (1 + r2)
    "inverse_multiquadric": [("Add", ["one"]), ("Sqrt", []), ("Reciprocal", [])],  # 1 / sqrt(1 + r2)
}


def folded_weights(model: TrajectoryModel) -> dict[str, np.ndarray]:
    """The folded graph's constants, computed in float64 and stored as float32 (see the module docstring).

    A [5, K], a [K]: d = (Z ((q - mu) / sigma) - c) * eps = q A + a.
    W [K, 155], c [155]: out = g(q) + e * ((phi - phi_mean) H^T + b) * s + m) = q G + phi W + c.
    G [5, 155]: g(q) is linear in q, so G's rows are g of the unit queries.
    """
    features = model.features
    if not isinstance(features, LatentRbfLayer):
        raise ExportError(f"only MP-RBFN folds, not {model.config.architecture}")
    with torch.no_grad():
        f64 = {k: v.detach().double() for k, v in model.state_dict().items()}
        z, eps = f64["features.z.weight"], torch.exp(f64["features.log_eps"])  # [K, 5], [K]
        mu, sigma = f64["q_mean"], f64["q_std"]
        latent_a = (z / sigma).T * eps  # [5, K]
        latent_b = -(z @ (mu / sigma) + f64["features.centre"]) * eps
        envelope = f64["envelope"].reshape(-1)  # [155]; 0 where a boundary condition fixes the sample
        gain = f64["out_scale"] * envelope
        head_w, head_b = f64["head.weight"], f64["head.bias"]  # [155, K], [155]
        weights = head_w.T * gain  # [K, 155]
        offset = (head_b - head_w @ f64["phi_mean"]) * gain + f64["out_mean"] * envelope
        guess = model.guess(torch.eye(5, dtype=torch.float32)).double().reshape(5, -1)  # [5, 155]
    arrays = {"A": latent_a, "a": latent_b, "W": weights, "G": guess, "c": offset}
    return {k: np.ascontiguousarray(v.numpy().astype(np.float32)) for k, v in arrays.items()}


def folded_graph(model: TrajectoryModel) -> Any:
    """MP-RBFN as the five-kernel graph of the module docstring (an ``onnx.ModelProto``)."""
    from onnx import helper

    nodes = [helper.make_node("Gemm", [INPUT_NAME, "A", "a"], ["d"]), helper.make_node("Mul", ["d", "d"], ["r2"])]
    nodes += kernel_tail_nodes(_KERNEL_TAIL[model.config.kernel], "r2")
    nodes += [
        helper.make_node("Gemm", [INPUT_NAME, "G", "c"], ["g"]),
        helper.make_node("Gemm", ["phi", "W", "g"], ["flat"]),
        helper.make_node("Reshape", ["flat", "shape"], [OUTPUT_NAME]),
    ]
    return graph_model(nodes, folded_weights(model), "mp-rbfn-folded")


def kernel_tail_nodes(tail: Sequence[tuple[str, list[str]]], previous: str) -> list[Any]:
    """The nodes of a kernel's tail (``_KERNEL_TAIL``) applied to the tensor ``previous``; the last one writes
    ``phi`` [N, K]. The tail has at least one op."""
    from onnx import helper

    nodes = []
    for i, (op, extra) in enumerate(tail):
        name = "phi" if i == len(tail) - 1 else f"rho{i}"
        nodes.append(helper.make_node(op, [previous, *extra], [name]))
        previous = name
    return nodes


def graph_model(nodes: list[Any], constants: dict[str, np.ndarray], name: str) -> Any:
    """An ``onnx.ModelProto`` of ``nodes`` from ``queries`` [N, 5] to ``trajectories`` [N, 31, 5], with the
    ``constants`` the nodes use as initialisers (float32, int64 kept), plus ``one`` [1] and the output ``shape``."""
    from onnx import TensorProto, helper, numpy_helper

    constants = constants | {"one": np.ones(1), "shape": np.array([-1, N_NODES, len(STATE_ORDER)], np.int64)}
    used = {name for node in nodes for name in node.input}
    initializers = [
        numpy_helper.from_array(v if v.dtype == np.int64 else np.ascontiguousarray(v, np.float32), k)
        for k, v in constants.items()
        if k in used
    ]
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", len(QUERY_FIELDS)])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", N_NODES, len(STATE_ORDER)])],
        initializers,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="mp-rbfn")


def verified_export(model: TrajectoryModel) -> tuple[bytes, float, str]:
    """(ONNX bytes, parity, graph kind "folded" or "traced"): the folded graph when it passes the parity
    check, else the traced one (folding trades a few 1e-5 of float32 rounding for half the passes; a model
    whose head amplifies rounding more than that is served traced, never refused for it)."""
    if model.config.architecture == "mp-rbfn":
        folded = export_onnx(model)
        try:
            return folded, check_parity(model, folded), "folded"
        except ExportError as exc:
            log.warning("the folded graph fails parity (%s): exporting the traced graph", exc)
    model.eval()
    traced = checked_bytes(traced_graph(model))
    return traced, check_parity(model, traced), "traced"


def random_domain_queries(n: int, seed: int = 0, vehicle: VehicleProfile = PAPER) -> np.ndarray:
    """n queries drawn uniformly in the SPEC domain of ``vehicle``: v0, admissible delta0, thetaf, (xf, yf) in the
    annulus. Parity is a property of the graph, not of a vehicle: the export checks it on the paper's domain."""
    grid = SamplingGrid()
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(grid.v0_min, grid.v0_max, n)
    # |delta0| up to the g-g limit at t = 0 (v0^2 tan(delta) / l <= a_lat) and the steering limit.
    d_max = initial_steering_limit(v0, vehicle)
    delta0 = rng.uniform(-1.0, 1.0, n) * d_max
    radius = rng.uniform(r_min(v0, vehicle), r_max(v0, vehicle))
    bearing = rng.uniform(-0.8, 0.8, n)
    thetaf = rng.uniform(grid.thetaf_min, grid.thetaf_max, n)
    q = np.stack([v0, delta0, radius * np.cos(bearing), radius * np.sin(bearing), thetaf], axis=1)
    return q.astype(np.float32)


def check_parity(model: TrajectoryModel, onnx_bytes: bytes, n: int = PARITY_QUERIES, seed: int = 0) -> float:
    """Max abs difference onnxruntime vs PyTorch on n random in-domain queries; raises above the tolerance.

    The reference is the PyTorch model evaluated in float64: the trained function itself, not another
    float32 rounding of it (PyTorch's own float32 evaluation is typically ~5e-5 from it, see the tests).
    The tolerance is PARITY_TOLERANCE, or PARITY_FLOAT32_MARGIN x PyTorch's own float32 difference where
    that is larger (float32 cannot do better than its own rounding of the function).
    """
    queries = random_domain_queries(n, seed)
    got, want = onnx_answers(onnx_bytes, queries), float64_answers(model, queries)
    with torch.no_grad():
        torch_float32 = model.eval()(torch.from_numpy(queries)).double().numpy()
    if got.shape != want.shape:
        raise ExportError(f"ONNX output shape {list(got.shape)} differs from PyTorch's {list(want.shape)}")
    diff = float(np.abs(got - want).max())
    tolerance = max(PARITY_TOLERANCE, PARITY_FLOAT32_MARGIN * float(np.abs(torch_float32 - want).max()))
    if not diff <= tolerance:
        raise ExportError(
            f"ONNX and PyTorch differ by {diff:.2e} > {tolerance:.2e} on {n} queries (tolerance: "
            f"{PARITY_TOLERANCE:.0e} or {PARITY_FLOAT32_MARGIN}x PyTorch's own float32 difference)"
        )
    log.info("ONNX parity: max abs difference %.2e on %d queries", diff, n)
    return diff


def onnx_answers(onnx_bytes: bytes, queries: np.ndarray) -> np.ndarray:
    """The graph's trajectories of float32 ``queries`` [N, 5] through onnxruntime, as float64 [N, 31, 5]."""
    import onnxruntime as ort

    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    out: np.ndarray = session.run([OUTPUT_NAME], {INPUT_NAME: queries})[0]
    return out.astype(np.float64)


def float64_answers(model: TrajectoryModel, queries: np.ndarray) -> np.ndarray:
    """The reference of every export check: the PyTorch model evaluated in float64 (a copy; ``model`` stays
    float32), [N, 31, 5]."""
    with torch.no_grad():
        return copy.deepcopy(model).eval().double()(torch.from_numpy(queries).double()).numpy()
