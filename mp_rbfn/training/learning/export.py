"""ONNX export (SPEC I/O: ``queries`` float32 [N, F] -> ``trajectories`` float32 [N, 31, 5] and, where the model
has it, ``accelerations`` float32 [N, 31]; N dynamic, F = 5 or 6 in the a0 variant) and the parity check against
PyTorch that every export must pass before it is published.

MP-RBFN (the served architecture) is exported as a *folded* graph built here, not traced: every fixed
affine step is folded into the weights in float64 at export, so the graph is five kernels,

    d    = q A + a                 Gemm   [N, F] x [F, K]     input scaling, latent map Z, centres, eps
    phi  = rho(d * d)              Mul + the kernel's element-wise tail (gaussian: Neg, Exp)
    g    = q G + c                 Gemm   [N, F] x [F, 155]   eq. 14's interpolation g(q), output offsets
    out  = phi W + g               Gemm   [N, K] x [K, 155]   head, output scale, feature mean, envelope e(t)
    out -> [N, 31, 5]              Reshape

With accelerations the head has 186 columns, ordered [the 155 of the trajectories | a(t) at the 31 samples], and a
Split cuts ``out`` into the two outputs (one copy of [N, 186], against a second pass over phi [N, K] for two Gemms).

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
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mp_rbfn.kernel.contract import (
    ACCELERATIONS_NAME,
    INPUT_NAME,
    N_NODES,
    OUTPUT_NAME,
    STATE_ORDER,
    SamplingGrid,
    initial_acceleration_range,
    initial_steering_limit,
    query_fields,
    r_max,
    r_min,
)
from mp_rbfn.kernel.errors import MpRbfnError
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.training.learning.models import N_STATES, LatentRbfLayer, TrajectoryModel

log = logging.getLogger(__name__)

OPSET = 17
PARITY_QUERIES = 10_000
PARITY_TOLERANCE = 1e-4  # max abs difference in every state, SI units
# A head with small ridge amplifies float32 rounding: PyTorch's own float32 evaluation then strays past 1e-4 too.
# The export is held to that float32 floor with this margin rather than refusing a model float32 cannot do better.
PARITY_FLOAT32_MARGIN = 1.5
# a(t) [m/s^2] is an output beside the states, not one of them: the model learns it to ~0.2 m/s^2 off the grid, so
# its parity is held to 1e-3 m/s^2 (0.5 % of that; a wrong export, a column or offset astray, is off by >= 0.1).
ACCELERATION_PARITY_TOLERANCE_M_S2 = 1e-3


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
    names = output_names(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the legacy exporter is chosen on purpose
        torch.onnx.export(
            _Outputs(model),
            (torch.zeros(2, len(model.fields)),),
            buf,  # type: ignore[arg-type]  # file-like objects are accepted
            input_names=[INPUT_NAME],
            output_names=list(names),
            dynamic_axes={INPUT_NAME: {0: "N"}, **{name: {0: "N"} for name in names}},
            opset_version=OPSET,
            dynamo=False,  # the TorchScript exporter: no onnxscript dependency, a plain static graph
        )
    proto = onnx.load_from_string(buf.getvalue())
    # The exporter cannot see through the reshape to [-1, 31, 5]: state the static dims of the SPEC.
    for output, static in zip(proto.graph.output, ((N_NODES, len(STATE_ORDER)), (N_NODES,)), strict=False):
        dims = output.type.tensor_type.shape.dim
        for i, value in enumerate(static, start=1):
            dims[i].dim_value = value
    return proto


class _Outputs(torch.nn.Module):
    """The model as the graph's outputs: trajectories [N, 31, 5] (and accelerations [N, 31])."""

    def __init__(self, model: TrajectoryModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model.outputs(q)
        if self.model.n_columns > N_STATES:
            return out[..., :N_STATES], out[..., N_STATES]
        return (out,)


def output_names(model: TrajectoryModel) -> tuple[str, ...]:
    """The graph's outputs: ``trajectories``, and ``accelerations`` where the model has it."""
    return (OUTPUT_NAME, ACCELERATIONS_NAME) if model.n_columns > N_STATES else (OUTPUT_NAME,)


# The element-wise tail of each kernel, rho as a function of r2 = (eps r)^2 (models.rbf): ONNX ops applied
# in order to r2; "one" is the constant 1.
_KERNEL_TAIL: dict[str, list[tuple[str, list[str]]]] = {
    "gaussian": [("Neg", []), ("Exp", [])],  # exp(-r2)
    "inverse_quadratic": [("Add", ["one"]), ("Reciprocal", [])],  # 1 / (1 + r2)
    "inverse_multiquadric": [("Add", ["one"]), ("Sqrt", []), ("Reciprocal", [])],  # 1 / sqrt(1 + r2)
}


def folded_weights(model: TrajectoryModel) -> dict[str, np.ndarray]:
    """The folded graph's constants, computed in float64 and stored as float32 (see the module docstring).

    A [F, K], a [K]: d = (Z ((q - mu) / sigma) - c) * eps = q A + a.
    W [K, 31 C], c [31 C]: out = g(q) + e * ((phi - phi_mean) H^T + b) * s + m) = q G + phi W + c.
    G [F, 31 C]: g(q) is linear in q, so G's rows are g of the unit queries.
    Columns in the graph's order: the trajectories' 155 (sample-major, STATE_ORDER within), then a(t)'s 31.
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
        n_in = len(model.fields)
        guess = model.guess(torch.eye(n_in, dtype=torch.float32)).double().reshape(n_in, -1)  # [F, 31 C]
        order = torch.from_numpy(output_column_order(model.n_columns))
        weights, guess, offset = weights[:, order], guess[:, order], offset[order]
    arrays = {"A": latent_a, "a": latent_b, "W": weights, "G": guess, "c": offset}
    return {k: np.ascontiguousarray(v.numpy().astype(np.float32)) for k, v in arrays.items()}


def output_column_order(n_columns: int) -> np.ndarray:
    """[31 C] the model's head columns (sample-major, C per sample) in the graph's order: every sample's five
    trajectory states first, then a(t) at each sample (C = 6)."""
    cols = np.arange(N_NODES * n_columns).reshape(N_NODES, n_columns)
    return np.concatenate([cols[:, :N_STATES].reshape(-1), cols[:, N_STATES:].T.reshape(-1)])


def output_nodes(flat: str, n_columns: int) -> list[Any]:
    """The graph's tail from ``flat`` [N, 31 C] (graph order): ``trajectories`` [N, 31, 5], and with C = 6 a Split
    that also writes ``accelerations`` [N, 31]."""
    from onnx import helper

    if n_columns == N_STATES:
        return [helper.make_node("Reshape", [flat, "shape"], [OUTPUT_NAME])]
    return [
        helper.make_node("Split", [flat, "split"], ["flat_states", ACCELERATIONS_NAME], axis=1),
        helper.make_node("Reshape", ["flat_states", "shape"], [OUTPUT_NAME]),
    ]


def folded_graph(model: TrajectoryModel) -> Any:
    """MP-RBFN as the five-kernel graph of the module docstring (an ``onnx.ModelProto``)."""
    return folded_graph_of(folded_weights(model), model.config.kernel, model.n_columns)


def folded_graph_of(constants: dict[str, np.ndarray], kernel: str, n_columns: int) -> Any:
    """The five-kernel graph of folded ``constants`` (A, a, W, G, c), of ``kernel``, with C = ``n_columns``."""
    from onnx import helper

    nodes = [helper.make_node("Gemm", [INPUT_NAME, "A", "a"], ["d"]), helper.make_node("Mul", ["d", "d"], ["r2"])]
    nodes += kernel_tail_nodes(_KERNEL_TAIL[kernel], "r2")
    nodes += [
        helper.make_node("Gemm", [INPUT_NAME, "G", "c"], ["g"]),
        helper.make_node("Gemm", ["phi", "W", "g"], ["flat"]),
        *output_nodes("flat", n_columns),
    ]
    return graph_model(nodes, constants, "mp-rbfn-folded")


def kept_head_graph(model: TrajectoryModel, source: Path) -> Any:
    """``--keep-head``'s graph: the folded graph of the published version at ``source`` (its features and its 155
    trajectory columns, float32 as published) with ``model``'s a(t) columns folded beside them. Its trajectories are
    then the source's bit for bit, and only a(t) is this model's. Re-folding the whole model instead (its head
    unfolded from the source's float32 constants) puts its states 1.6e-4 from the float64 model, past the parity
    rule: ``mp-rbfn/4`` went out traced, at 1.14-1.67x v3's time (docs/training.md, "Model v5")."""
    from mp_rbfn.training.learning.transfer import folded_constants

    src, mine = folded_constants(source), folded_weights(model)
    n = N_NODES * N_STATES
    if model.n_columns != N_STATES + 1:
        raise ExportError(f"a kept head needs a model with the accelerations output; this one has {model.n_columns} "
                          "columns a sample")  # fmt: skip
    if src["W"].shape != (mine["W"].shape[0], n) or src["A"].shape != mine["A"].shape:
        raise ExportError(f"{source}: {src['A'].shape[0]} query fields, a head of {src['W'].shape[1]} columns over "
                          f"{src['W'].shape[0]} units; the model has {mine['A'].shape[0]} fields and "
                          f"{mine['W'].shape[0]} units, and a kept head is the trajectories' 155 columns")  # fmt: skip
    constants = {"A": src["A"], "a": src["a"], "c": np.concatenate([src["c"], mine["c"][n:]])}
    constants |= {k: np.concatenate([src[k], mine[k][:, n:]], axis=1) for k in ("W", "G")}  # [K | F, 186]
    return folded_graph_of({k: v.astype(np.float32) for k, v in constants.items()}, model.config.kernel, N_STATES + 1)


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
    """An ``onnx.ModelProto`` of ``nodes`` from ``queries`` [N, F] (F: the rows of ``constants["G"]``) to
    ``trajectories`` [N, 31, 5] (and ``accelerations`` [N, 31] where a node writes it), with the ``constants`` the
    nodes use as initialisers (float32, int64 kept), plus ``one`` [1], the output ``shape`` and the ``split``."""
    from onnx import TensorProto, helper, numpy_helper

    n_in = constants["G"].shape[0]
    constants = constants | {"one": np.ones(1), "shape": np.array([-1, N_NODES, len(STATE_ORDER)], np.int64),
                             "split": np.array([N_NODES * N_STATES, N_NODES], np.int64)}  # fmt: skip
    written = {name for node in nodes for name in node.output}
    outputs = [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", N_NODES, len(STATE_ORDER)])]
    if ACCELERATIONS_NAME in written:
        outputs.append(helper.make_tensor_value_info(ACCELERATIONS_NAME, TensorProto.FLOAT, ["N", N_NODES]))
    used = {name for node in nodes for name in node.input}
    initializers = [
        numpy_helper.from_array(v if v.dtype == np.int64 else np.ascontiguousarray(v, np.float32), k)
        for k, v in constants.items()
        if k in used
    ]
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", n_in])],
        outputs,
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


def verified_kept_head_export(model: TrajectoryModel, source: Path) -> tuple[bytes, float]:
    """(ONNX bytes, parity) of ``kept_head_graph``, checked: its trajectories equal the source graph's exactly on the
    parity queries, and its a(t) is the model's within max(ACCELERATION_PARITY_TOLERANCE_M_S2, PARITY_FLOAT32_MARGIN x
    PyTorch's own float32 difference). The parity returned is the largest difference of all its columns from the
    model in float64 (the trajectories' part of it is the kept head's own gap). ExportError where either fails."""
    from mp_rbfn.training.learning.transfer import source_graph

    onnx_bytes = checked_bytes(kept_head_graph(model, source))
    queries, got, want, torch_float32 = parity_outputs(model, onnx_bytes, PARITY_QUERIES, 0)
    theirs = onnx_answers(source_graph(source).read_bytes(), queries)  # float64 of float32, as ``got``
    if not np.array_equal(got[..., :N_STATES], theirs):
        gap = float(np.abs(got[..., :N_STATES] - theirs).max())
        raise ExportError(f"the kept head's trajectories differ from {source}'s by {gap:.2e}: not the same graph "
                          "(another kernel?)")  # fmt: skip
    diff = acceleration_parity(got, want, torch_float32)
    log.info("kept head: the trajectories of %s exactly, a(t) within %.2e m/s^2", source, diff)
    return onnx_bytes, float(np.abs(got - want).max())


def random_domain_queries(
    n: int, seed: int = 0, vehicle: VehicleProfile = PAPER, variant: str = "free-a0"
) -> np.ndarray:
    """n queries drawn uniformly in the SPEC domain of ``vehicle``: v0, admissible delta0, thetaf, (xf, yf) in the
    annulus; in the a0 variant also a0, uniform over the g-g ellipse's range at t = 0 (the third field). Parity is a
    property of the graph, not of a vehicle: the export checks it on the paper's domain."""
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
    if "a0" in query_fields(variant):
        lo, hi = initial_acceleration_range(v0, delta0, vehicle)
        a0 = lo + rng.uniform(0.0, 1.0, n) * (hi - lo)
        q = np.insert(q, 2, np.nan_to_num(a0), axis=1)
    return q.astype(np.float32)


def check_parity(model: TrajectoryModel, onnx_bytes: bytes, n: int = PARITY_QUERIES, seed: int = 0) -> float:
    """Max abs difference onnxruntime vs PyTorch on n random in-domain queries; raises above the tolerance.

    The reference is the PyTorch model evaluated in float64: the trained function itself, not another
    float32 rounding of it (PyTorch's own float32 evaluation is typically ~5e-5 from it, see the tests).
    The tolerance is PARITY_TOLERANCE, or PARITY_FLOAT32_MARGIN x PyTorch's own float32 difference where
    that is larger (float32 cannot do better than its own rounding of the function).
    """
    _, got, want, torch_float32 = parity_outputs(model, onnx_bytes, n, seed)
    if got.shape != want.shape:
        raise ExportError(f"ONNX output shape {list(got.shape)} differs from PyTorch's {list(want.shape)}")
    states = np.s_[..., :N_STATES]
    diff = float(np.abs(got[states] - want[states]).max())
    tolerance = max(PARITY_TOLERANCE, PARITY_FLOAT32_MARGIN * float(np.abs(torch_float32[states] - want[states]).max()))
    if not diff <= tolerance:
        raise ExportError(
            f"ONNX and PyTorch differ by {diff:.2e} > {tolerance:.2e} on {n} queries (tolerance: "
            f"{PARITY_TOLERANCE:.0e} or {PARITY_FLOAT32_MARGIN}x PyTorch's own float32 difference)"
        )
    if got.shape[-1] > N_STATES:
        acceleration_parity(got, want, torch_float32)
    diff = float(np.abs(got - want).max())
    log.info("ONNX parity: max abs difference %.2e on %d queries", diff, n)
    return diff


def parity_outputs(
    model: TrajectoryModel, onnx_bytes: bytes, n: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The parity check's inputs: n random in-domain queries [n, F] (float32), the graph's outputs, the float64 model's
    and PyTorch's own float32 ones (each [n, 31, C], float64)."""
    queries = random_domain_queries(n, seed, variant=model.config.variant)
    got, want = onnx_outputs(onnx_bytes, queries), float64_outputs(model, queries)
    with torch.no_grad():
        torch_float32 = model.eval().outputs(torch.from_numpy(queries)).double().numpy()
    return queries, got, want, torch_float32


def acceleration_parity(got: np.ndarray, want: np.ndarray, torch_float32: np.ndarray) -> float:
    """The a(t) column's max abs difference [m/s^2] of the graph's outputs ``got`` from the float64 model's ``want``
    (both [N, 31, 6]); ExportError above max(ACCELERATION_PARITY_TOLERANCE_M_S2, PARITY_FLOAT32_MARGIN x PyTorch's own
    float32 difference ``torch_float32``)."""
    acc = np.s_[..., N_STATES:]
    diff = float(np.abs(got[acc] - want[acc]).max())
    own = float(np.abs(torch_float32[acc] - want[acc]).max())
    tolerance = max(ACCELERATION_PARITY_TOLERANCE_M_S2, PARITY_FLOAT32_MARGIN * own)
    if not diff <= tolerance:
        raise ExportError(f"the graph's a(t) differs from the model's by {diff:.2e} > {tolerance:.2e} m/s^2")
    return diff


def onnx_answers(onnx_bytes: bytes, queries: np.ndarray) -> np.ndarray:
    """The graph's trajectories of float32 ``queries`` [N, F] through onnxruntime, as float64 [N, 31, 5]."""
    return onnx_outputs(onnx_bytes, queries)[..., :N_STATES]


def onnx_outputs(onnx_bytes: bytes, queries: np.ndarray) -> np.ndarray:
    """Every output of the graph as the model's columns [N, 31, C] float64: the trajectories, then a(t) where the
    graph has ``accelerations``."""
    import onnxruntime as ort

    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    out = session.run(names, {INPUT_NAME: queries})
    columns = [out[0]] + ([out[names.index(ACCELERATIONS_NAME)][..., None]] if ACCELERATIONS_NAME in names else [])
    return np.concatenate(columns, axis=2).astype(np.float64)


def float64_answers(model: TrajectoryModel, queries: np.ndarray) -> np.ndarray:
    """The reference of every export check: the PyTorch model evaluated in float64 (a copy; ``model`` stays
    float32), [N, 31, 5]."""
    return float64_outputs(model, queries)[..., :N_STATES]


def float64_outputs(model: TrajectoryModel, queries: np.ndarray) -> np.ndarray:
    """``float64_answers`` with every output column [N, 31, C] (``TrajectoryModel.outputs``)."""
    with torch.no_grad():
        return copy.deepcopy(model).eval().double().outputs(torch.from_numpy(queries).double()).numpy()
