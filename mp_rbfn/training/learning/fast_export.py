"""A fast variant of MP-RBFN's folded graph (issue 15, item 2): a low-rank head and, optionally, a quadratic front.

Where the time goes (docs/benchmarks.md, "A fast variant"): at 13 000 queries the head GEMM phi W ([N, K] x [K, 155])
is ~40-55 % of the folded graph, the latent Gemm and its element-wise passes over [N, K] most of the rest. int8 does
not pay here: 8-bit phi adds ~0.04 m however the head is fitted, and 16-bit phi in two bytes costs more passes
than it saves. What does pay is that the head's 155 outputs (31 samples x 5 states of smooth trajectories) span
few directions: over in-domain queries the outputs y = phi W of v2 have singular values falling from 101 (1st) to
0.04 (40th) and 0.005 (60th). So

    out = phi (W V) V^T + g(q)        V [155, r]: the top r eigenvectors of E[y^T y], y = phi W

is W's best rank-r approximation in the norm of the outputs themselves (min E|phi (W - X)|^2 over rank r is
X = W V V^T, with V from E[(phi W)^T (phi W)]): two GEMMs, [N, K] x [K, r] and [N, r] x [r, 155], whose cost is
~r/155 of the one. Columns of W that the boundary conditions fix to zero stay exactly zero (those samples are still
g(q) exactly). On v2 (2048 units), against the fp32 graph on the off-grid test set, rank 48 adds 0.0008 m mean
position error (0.003 m max), rank 32 0.003 m, rank 64 0.0002 m; against the float64 model on random in-domain
queries (the check below, harder than the data) 0.0024, 0.012 and 0.0006 m.

The *quadratic front* (``front="quadratic"``) computes r2 = (q A + a)^2 as one MatMul of the centred query's
features [q'_i q'_j (i <= j: 15), q'_i (5), 1], q' = q - m: two passes over [N, K] (MatMul, Exp) instead of Gemm
(which broadcasts its bias in a pass of its own), Mul, Neg and Exp. It pays most in one large call (DRAM-bound
passes); in the server's cache-sized slices its inner dimension of 21 against 5 costs part of what it saves (measure:
benchmarks/bench_quantisation.py).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from mp_rbfn.kernel.contract import INPUT_NAME, N_NODES, QUERY_FIELDS
from mp_rbfn.training.learning.export import (
    _KERNEL_TAIL,
    ExportError,
    checked_bytes,
    float64_outputs,
    folded_weights,
    graph_model,
    kernel_tail_nodes,
    onnx_outputs,
    output_nodes,
    random_domain_queries,
)
from mp_rbfn.training.learning.models import TrajectoryModel

Front = Literal["served", "quadratic"]
DEFAULT_HEAD_RANK = 48
FIT_QUERIES = 20_000  # in-domain queries of the output moments (seed FIT_SEED; the check uses other queries)
FIT_SEED = 1
CHECK_QUERIES = 10_000
ADDED_TOLERANCE_M = 0.01  # mean position difference to the float64 model allowed (issue 15's target)

# rho(r2) of each kernel in numpy, as _KERNEL_TAIL's ONNX ops compute it (float64 here).
_RHO = {
    "gaussian": lambda r2: np.exp(-r2),
    "inverse_quadratic": lambda r2: 1.0 / (1.0 + r2),
    "inverse_multiquadric": lambda r2: 1.0 / np.sqrt(1.0 + r2),
}


def lowrank_head(
    weights: dict[str, np.ndarray], kernel: str, rank: int, n: int = FIT_QUERIES, seed: int = FIT_SEED
) -> tuple[np.ndarray, np.ndarray]:
    """(P [K, r], Q [r, 155]) with P Q = W V V^T, V the top r eigenvectors of E[y^T y], y = phi(q) W over n random
    in-domain queries (float64). Q's columns where W's column is zero are exactly zero."""
    a_mat, a_vec = weights["A"].astype(np.float64), weights["a"].astype(np.float64)
    w = weights["W"].astype(np.float64)  # [K, 155]
    live = np.flatnonzero(np.any(w != 0.0, axis=0))  # the columns the boundary conditions do not fix
    rank = int(min(rank, len(live), w.shape[0]))
    moment = np.zeros((len(live), len(live)))
    rho = _RHO[kernel]
    queries = random_domain_queries(n, seed).astype(np.float64)
    for start in range(0, n, 4096):
        y = rho((queries[start : start + 4096] @ a_mat + a_vec) ** 2) @ w[:, live]
        moment += y.T @ y
    _, vectors = np.linalg.eigh(moment / n)  # ascending eigenvalues
    v = vectors[:, ::-1][:, :rank]  # [live, r]
    q_mat = np.zeros((rank, w.shape[1]))
    q_mat[:, live] = v.T
    return w[:, live] @ v, q_mat


def fast_graph(model: TrajectoryModel, rank: int = DEFAULT_HEAD_RANK, front: Front = "quadratic") -> Any:
    """The folded graph with a rank-``rank`` head (and the quadratic front if asked): an ``onnx.ModelProto``."""
    return fast_graph_of(folded_weights(model), model.config.kernel, rank, front)


def fast_graph_of(
    f: dict[str, np.ndarray], kernel: str, rank: int = DEFAULT_HEAD_RANK, front: Front = "quadratic"
) -> Any:
    """``fast_graph`` of the folded graph's constants ``f`` (A, a, W, G, c: ``folded_weights``, or the
    initialisers of a folded ONNX graph) and the model's kernel."""
    from onnx import helper

    if f["A"].shape[0] != len(QUERY_FIELDS):
        raise ExportError(f"the fast variant takes the paper's {len(QUERY_FIELDS)} query fields, this graph "
                          f"{f['A'].shape[0]}")  # fmt: skip
    p_mat, q_mat = lowrank_head(f, kernel, rank)
    constants: dict[str, np.ndarray] = {"G": f["G"], "c": f["c"], "P": p_mat, "Q": q_mat}
    nodes = []
    tail = list(_KERNEL_TAIL[kernel])
    if front == "served":
        constants |= {"A": f["A"], "a": f["a"]}
        nodes += [helper.make_node("Gemm", [INPUT_NAME, "A", "a"], ["d"]), helper.make_node("Mul", ["d", "d"], ["r2"])]
        previous = "r2"
    else:
        # (q' A + b)_k^2 = sum_ij q'_i q'_j A_ik A_jk + 2 b_k sum_i q'_i A_ik + b_k^2, b = a + m A, in float64.
        # m (the domain's mean query) keeps the products small: float32 parity stays that of the served graph.
        a_mat, a_vec = f["A"].astype(np.float64), f["a"].astype(np.float64)
        mid = random_domain_queries(4096, 0).astype(np.float64).mean(axis=0)
        b = a_vec + mid @ a_mat
        # The 15 products q'_i q'_j, i <= j (the off-diagonal ones twice): 21 features, not 31.
        upper_i, upper_j = np.triu_indices(len(QUERY_FIELDS))
        pair = a_mat[upper_i] * a_mat[upper_j] * np.where(upper_i == upper_j, 1.0, 2.0)[:, None]
        rows = np.concatenate([pair, 2.0 * a_mat * b, (b * b)[None]])
        previous = "r2"
        if tail[0][0] == "Neg":  # gaussian: the MatMul gives -r2 directly, one pass fewer
            rows, tail, previous = -rows, tail[1:], "neg_r2"
        constants |= {"B": rows, "m": mid, "ax1": np.array([1], np.int64), "ax2": np.array([2], np.int64),
                      "i0": np.array([0], np.int64), "s25": np.array([-1, 25], np.int64),
                      "upper": (upper_i * len(QUERY_FIELDS) + upper_j).astype(np.int64)}  # fmt: skip
        nodes += [
            helper.make_node("Sub", [INPUT_NAME, "m"], ["qc"]),
            helper.make_node("Unsqueeze", ["qc", "ax2"], ["qc_i"]),
            helper.make_node("Unsqueeze", ["qc", "ax1"], ["qc_j"]),
            helper.make_node("Mul", ["qc_i", "qc_j"], ["qq"]),  # [N, 5, 5]
            helper.make_node("Reshape", ["qq", "s25"], ["qq_flat"]),
            helper.make_node("Gather", ["qq_flat", "upper"], ["qq_upper"], axis=1),  # [N, 15]
            # A ones column [N, 1] for the constant row (not Gemm's bias: see the module docstring).
            helper.make_node("Shape", [INPUT_NAME], ["q_shape"]),
            helper.make_node("Slice", ["q_shape", "i0", "ax1"], ["n_rows"]),
            helper.make_node("Concat", ["n_rows", "ax1"], ["ones_shape"], axis=0),
            helper.make_node("Expand", ["one", "ones_shape"], ["ones"]),
            helper.make_node("Concat", ["qq_upper", "qc", "ones"], ["features"], axis=1),  # [N, 21]
            helper.make_node("MatMul", ["features", "B"], [previous]),
        ]
    nodes += kernel_tail_nodes(tail, previous)  # every kernel's tail has at least one op left
    nodes += [
        helper.make_node("Gemm", [INPUT_NAME, "G", "c"], ["g"]),
        helper.make_node("MatMul", ["phi", "P"], ["h"]),  # [N, r]
        helper.make_node("Gemm", ["h", "Q", "g"], ["flat"]),  # [N, 31 C]
        *output_nodes("flat", q_mat.shape[1] // N_NODES),
    ]
    return graph_model(nodes, constants, f"mp-rbfn-folded-rank{p_mat.shape[1]}")


def added_error(model: TrajectoryModel, onnx_bytes: bytes, n: int = CHECK_QUERIES, seed: int = 0) -> dict[str, float]:
    """The graph against the float64 PyTorch model on n random in-domain queries: mean and max over queries of the
    mean position difference [m], and the max abs difference of any state."""
    queries = random_domain_queries(n, seed)
    diff = onnx_outputs(onnx_bytes, queries) - float64_outputs(model, queries)
    position = np.hypot(diff[..., 0], diff[..., 1]).mean(axis=1)
    return {
        "position_mean_m": float(position.mean()),
        "position_max_m": float(position.max()),
        "max_abs": float(np.abs(diff).max()),
    }


def verified_fast_export(
    model: TrajectoryModel, rank: int = DEFAULT_HEAD_RANK, front: Front = "quadratic"
) -> tuple[bytes, dict[str, Any]]:
    """(ONNX bytes, the variant's manifest entry): the fast graph, checked by onnx.checker and held to
    ADDED_TOLERANCE_M mean position difference to the float64 model (raises ExportError above it)."""
    if model.config.architecture != "mp-rbfn":
        raise ExportError(f"only MP-RBFN has a fast variant, not {model.config.architecture}")
    model.eval()
    proto = fast_graph(model, rank, front)
    onnx_bytes = checked_bytes(proto)
    added = added_error(model, onnx_bytes)
    if not added["position_mean_m"] <= ADDED_TOLERANCE_M:
        raise ExportError(
            f"the rank-{rank} head adds {added['position_mean_m']:.4f} m mean position error > {ADDED_TOLERANCE_M} m"
        )
    head_rank = int(next(i for i in proto.graph.initializer if i.name == "P").dims[1])
    entry = {
        "kind": "low-rank head",
        "head_rank": head_rank,
        "front": front,
        "description": "out = phi (W V) V^T + g(q), V the top head_rank eigenvectors of the head outputs' second "
        f"moment over {FIT_QUERIES} random in-domain queries (mp_rbfn.training.learning.fast_export)",
        "added_vs_float64_model": {"queries": f"{CHECK_QUERIES} random in-domain queries, seed 0", **added},
    }
    return onnx_bytes, entry
