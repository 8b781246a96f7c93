"""A fast variant (low-rank head, int8 quantisation): time and added error against the fp32 model, side by side.

Variants of the served (folded) graph, all run by onnxruntime with the server's session options:

- ``quantize_dynamic``: onnxruntime's dynamic quantisation of the whole graph (int8 weights per channel,
  activations uint8 per call; it also quantises the latent Gemm of the raw queries);
- the fast variants of ``mp_rbfn.training.learning.fast_export``: fp32, the head W replaced by its best rank-r
  approximation in the outputs' norm, (W V) V^T (two GEMMs, ~r/155 of the head's multiply-adds), with the served
  front or the quadratic front below;
- hand-built graphs from the folded weights (A, a, W, G, c; ``mp_rbfn.training.learning.export``):
  * *quadratic front* (fp32): -r2 = -(q A + a)^2 as one MatMul of the features [q'_i q'_j (i <= j), q'_i, 1] of
    the centred query q' (21 features) and Exp: two passes over [N, K] instead of the served Gemm (+ its bias
    pass), Mul, Neg, Exp;
  * *int8 head*: phi quantised to uint8 with the static scale 1/255 (phi = exp(-r2) is in [0, 1]) and W int8 per
    output column (symmetric), ``MatMulIntegerToFloat`` (MLAS U8S8: AVX-512 VNNI / AMX); W in one level or two
    (W = s_hi W_hi + s_lo W_lo, two GEMMs accumulated in fp32);
  * *phi on a 16-bit grid*: x = 65 280 phi (the factor folded into the Exp), hi = round(x / 256) and
    lo = floor(x) - 256 hi in [-128, 127] (as uint8 with zero point 128), three U8S8 GEMMs (hi W_hi, hi W_lo, lo W_hi).

Measured: time of 50 and 13 000 queries at 2 intra-op threads, 13 000 in one call and in the server's slices
(``CACHE_SLICE_ROWS`` rows a call), round-robin; the added error on the off-grid test set's queries
(``tests/fixtures/offgrid.npz``): mean and max over MPs of the mean position difference to the fp32 model's
trajectories [m] (an upper bound of the added error against the OCP solutions), and the mean velocity difference.

Issue 15's target for a fast variant: time <= 0.6x fp32 at <= 0.01 m added mean position error.

    .venv/bin/python benchmarks/bench_quantisation.py [--quick] [--write-docs]
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import common
import numpy as np
from numpy.typing import ArrayLike

from mp_rbfn.kernel.contract import INPUT_NAME, N_NODES, OUTPUT_NAME, QUERY_FIELDS, STATE_ORDER

FIXTURE = common.REPO / "tests" / "fixtures" / "offgrid.npz"
TARGET_RATIO, TARGET_ADDED_M = 0.6, 0.01
FP32 = "fp32 (served)"
GRID = 255.0 * 256.0  # the 16-bit grid of phi: x = GRID * phi, hi = round(x / 256) in [0, 255]


def dynamic_variant(fp32: Path, out_dir: Path) -> bytes:
    """onnxruntime's dynamic quantisation of the whole graph, int8 weights per channel (the best setting of the
    earlier runs: per tensor and uint8 weights were worse)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    path = out_dir / "dynamic.onnx"
    quantize_dynamic(str(fp32), str(path), op_types_to_quantize=["Gemm", "MatMul"], weight_type=QuantType.QInt8,
                     per_channel=True)  # fmt: skip
    return path.read_bytes()


class GraphBuilder:
    """Nodes and constants of one ONNX graph queries [N, 5] -> trajectories [N, 31, 5]."""

    def __init__(self) -> None:
        self.nodes: list[Any] = []
        self.constants: dict[str, np.ndarray] = {}

    def const(self, name: str, value: ArrayLike, dtype: Any = np.float32) -> str:
        self.constants[name] = np.ascontiguousarray(np.asarray(value, dtype=dtype))
        return name

    def op(self, op_type: str, inputs: Sequence[str], output: str, domain: str = "", **attrs: Any) -> str:
        from onnx import helper

        self.nodes.append(helper.make_node(op_type, list(inputs), [output], domain=domain, **attrs))
        return output

    def proto(self) -> bytes:
        from onnx import TensorProto, helper, numpy_helper

        graph = helper.make_graph(
            self.nodes,
            "mp-rbfn-variant",
            [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", len(QUERY_FIELDS)])],
            [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", N_NODES, len(STATE_ORDER)])],
            [numpy_helper.from_array(v, k) for k, v in self.constants.items()],
        )
        opsets = [helper.make_opsetid("", 21), helper.make_opsetid("com.microsoft", 1)]
        model = helper.make_model(graph, opset_imports=opsets, producer_name="bench_quantisation")
        model.ir_version = 10  # opset 21
        return bytes(model.SerializeToString())


def folded_model_path() -> Path:
    """The served default's graph where it is a folded graph of the trajectories alone, else the newest version of
    the model published so, whose variants these are (v3): the variants are of the 155-column head, and the default
    (v5) also has a(t)'s 31 columns (v4 was traced: its folded graph missed the export's parity rule)."""
    from mp_rbfn.service.registry import Registry

    served = common.model_dir() / "model.onnx"
    if trajectories_only_folded(served):
        return served
    for version in reversed(Registry(common.MODELS_DIR).versions(common.MODEL_NAME)):  # newest first
        path = common.MODELS_DIR / common.MODEL_NAME / str(version) / "model.onnx"
        if path.is_file() and trajectories_only_folded(path):
            return path
    return served


def trajectories_only_folded(path: Path) -> bool:
    """Is the graph at ``path`` folded, with the trajectories' 155 head columns and no more?"""
    arrays = folded_arrays(path.read_bytes())
    return arrays is not None and arrays["W"].shape[1] == N_NODES * len(STATE_ORDER)


def folded_arrays(onnx_bytes: bytes) -> dict[str, np.ndarray] | None:
    """The folded graph's constants in float64 (None for a traced graph)."""
    import onnx
    from onnx import numpy_helper

    proto = onnx.load_from_string(onnx_bytes)
    arrays = {i.name: numpy_helper.to_array(i).astype(np.float64) for i in proto.graph.initializer}
    return arrays if {"A", "a", "W", "G", "c"} <= arrays.keys() else None


def int8_columns(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric int8 per output column: (int8 [K, M], float32 scale [M]) with w ~ q * scale."""
    scale = np.abs(w).max(axis=0) / 127.0
    scale[scale == 0] = 1.0  # the boundary-fixed samples' columns are exactly zero
    return np.clip(np.round(w / scale), -127, 127).astype(np.int8), scale.astype(np.float32)


def served_front(b: GraphBuilder, f: dict[str, np.ndarray]) -> str:
    """phi = exp(-(q A + a)^2) as the served graph computes it: Gemm, Mul, Neg, Exp."""
    d = b.op("Gemm", [INPUT_NAME, b.const("A", f["A"]), b.const("a", f["a"])], "d")
    return b.op("Exp", [b.op("Neg", [b.op("Mul", [d, d], "r2")], "nr2")], "phi")


def quadratic_front(b: GraphBuilder, f: dict[str, np.ndarray], scale: float = 1.0) -> str:
    """scale * phi = exp(F B) with F = [q'_i q'_j (i <= j: 15), q'_i (5), 1] [N, 21], q' = q - m:
    (q' A + b)_k^2 = sum_ij q'_i q'_j A_ik A_jk + 2 b_k sum_i q'_i A_ik + b_k^2 with b = a + m A, so B's rows are
    -A_ik A_jk (twice off the diagonal), -2 A_ik b_k and ln(scale) - b_k^2 (folded in float64), as
    ``mp_rbfn.training.learning.fast_export``'s front. The constant row takes a ones column rather than Gemm's
    bias, which onnxruntime broadcasts into the output in a pass of its own. m, the centre of the query domain,
    keeps the products small: float32 parity with the float64 model stays ~8e-5, as served."""
    a_mat, a_vec = f["A"], f["a"]
    mid = common.queries(4096, 0).astype(np.float64).mean(axis=0)
    bias = a_vec + mid @ a_mat
    upper_i, upper_j = np.triu_indices(len(QUERY_FIELDS))
    pair = -a_mat[upper_i] * a_mat[upper_j] * np.where(upper_i == upper_j, 1.0, 2.0)[:, None]
    rows = [pair, -2.0 * a_mat * bias, np.log(scale) - bias**2]
    qc = b.op("Sub", [INPUT_NAME, b.const("m", mid)], "qc")
    outer = b.op("Mul", [b.op("Unsqueeze", [qc, b.const("ax2", [2], np.int64)], "qc_i"),
                         b.op("Unsqueeze", [qc, b.const("ax1", [1], np.int64)], "qc_j")], "qq")  # fmt: skip
    flat = b.op("Reshape", [outer, b.const("s25", [-1, 25], np.int64)], "qqf")
    upper = b.op("Gather", [flat, b.const("upper", upper_i * len(QUERY_FIELDS) + upper_j, np.int64)], "qqu", axis=1)
    rows_n = b.op("Slice", [b.op("Shape", [INPUT_NAME], "qshape"), b.const("i0", [0], np.int64), "ax1"], "n")
    ones = b.op("Expand", [b.const("one", [1.0]), b.op("Concat", [rows_n, "ax1"], "n1", axis=0)], "ones")
    feats = b.op("Concat", [upper, qc, ones], "F", axis=1)
    return b.op("Exp", [b.op("MatMul", [feats, b.const("B", np.concatenate([rows[0], rows[1], rows[2][None]]))], "t")],
                "phi")  # fmt: skip


def finish_graph(b: GraphBuilder, flat: str) -> bytes:
    b.op("Reshape", [flat, b.const("shape", [-1, N_NODES, len(STATE_ORDER)], np.int64)], OUTPUT_NAME)
    return b.proto()


def int8_gemm(b: GraphBuilder, a_u8: str, a_scale: str, a_zero: str, w: np.ndarray, name: str) -> str:
    """a W for uint8 a (zero point a_zero) and int8 W per column, accumulated in int32, out in float32."""
    wq, ws = int8_columns(w)
    inputs = [a_u8, b.const(name, wq, np.int8), a_scale, b.const(name + "_s", ws), a_zero]
    return b.op("MatMulIntegerToFloat", inputs, name + "_y", domain="com.microsoft")


def two_level(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """W = W_hi + W_lo with W_hi on W's int8 grid and W_lo the residual (quantised again by int8_gemm)."""
    wq, ws = int8_columns(w)
    hi = wq.astype(np.float64) * ws
    return hi, w - hi


def hand_built(f: dict[str, np.ndarray]) -> dict[str, bytes]:
    """The hand-built variants of the module docstring, by name."""
    graphs: dict[str, bytes] = {}
    w_mat = f["W"]

    b = GraphBuilder()
    g = b.op("Gemm", [INPUT_NAME, b.const("G", f["G"]), b.const("c", f["c"])], "g")
    flat = b.op("Gemm", [quadratic_front(b, f), b.const("W", w_mat), g], "flat")
    graphs["fp32, quadratic front"] = finish_graph(b, flat)

    for front, levels in (("served front", 1), ("quadratic front", 2)):
        b = GraphBuilder()
        phi = served_front(b, f) if front == "served front" else quadratic_front(b, f)
        g = b.op("Gemm", [INPUT_NAME, b.const("G", f["G"]), b.const("c", f["c"])], "g")
        scale, zero = b.const("phi_s", 1.0 / 255.0), b.const("phi_z", 0, np.uint8)
        pq = b.op("QuantizeLinear", [phi, scale, zero], "phi_q")
        parts = two_level(w_mat) if levels == 2 else (w_mat,)
        out = g
        for i, part in enumerate(parts):
            out = b.op("Add", [out, int8_gemm(b, pq, scale, zero, part, f"W{i}")], f"acc{i}")
        name = f"int8 head, phi uint8, W {'two-level' if levels == 2 else 'one level'}, {front}"
        graphs[name] = finish_graph(b, out)

    # phi on the 16-bit grid: x = GRID phi, v = floor(x) (Cast), hi = round(x / 256) (QuantizeLinear), so
    # r = v - 256 hi is in [-128, 127] and (v xor 128) mod 256 = r + 128 (the Xor on uint16 keeps onnxruntime
    # from fusing the two Casts into one float -> uint8 Cast, whose out-of-range values C++ leaves undefined).
    b = GraphBuilder()
    x = quadratic_front(b, f, scale=GRID)
    # E[x - floor(x)] = 1/2: the truncation's mean, back in the offset c.
    c_trunc = f["c"] + 0.5 / GRID * w_mat.sum(axis=0)
    g = b.op("Gemm", [INPUT_NAME, b.const("G", f["G"]), b.const("c", c_trunc)], "g")
    v = b.op("Cast", [x], "v", to=4)  # UINT16
    hi = b.op("QuantizeLinear", [x, b.const("s256", 256.0), b.const("z0", 0, np.uint8)], "hi")
    lo = b.op("Cast", [b.op("BitwiseXor", [v, b.const("x80", [128], np.uint16)], "vx")], "lo", to=2)  # UINT8
    w_hi, w_lo = two_level(w_mat)
    s_hi, s_lo = b.const("s_hi", 256.0 / GRID), b.const("s_lo", 1.0 / GRID)
    terms = [int8_gemm(b, hi, s_hi, "z0", w_hi, "Whh"), int8_gemm(b, hi, s_hi, "z0", w_lo, "Whl"),
             int8_gemm(b, lo, s_lo, b.const("z128", 128, np.uint8), w_hi, "Wlh")]  # fmt: skip
    out = g
    for i, term in enumerate(terms):
        out = b.op("Add", [out, term], f"acc{i}")
    graphs["int8 head, phi 16-bit grid (hi, lo), W two-level, quadratic front"] = finish_graph(b, out)
    return graphs


def fast_variants(f: dict[str, np.ndarray], kernel: str) -> dict[str, bytes]:
    """The low-rank heads of ``mp_rbfn.training.learning.fast_export`` (``mp-rbfn publish --head-rank R``)."""
    from mp_rbfn.training.learning.export import checked_bytes
    from mp_rbfn.training.learning.fast_export import Front, fast_graph_of

    settings: tuple[tuple[int, Front], ...] = ((48, "quadratic"), (48, "served"), (64, "quadratic"), (32, "quadratic"))
    return {
        f"fp32, rank-{rank} head, {front} front": checked_bytes(fast_graph_of(f, kernel, rank, front))
        for rank, front in settings
    }


def interleaved_ms(calls: dict[str, Callable[[], object]], rounds: int) -> dict[str, float]:
    """Median ms per call of each of ``calls``, timed round-robin (one call of each variant per round), so that
    a change of the background load hits every variant alike."""
    seconds: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            seconds[name].append(time.perf_counter() - t0)
    return {name: float(np.median(v)) * 1e3 for name, v in seconds.items()}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_quantisation.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--rounds", type=int, default=25, help="round-robin rounds of 13 000-query calls (x20 at 50)")
    args = p.parse_args(argv)
    import logging

    logging.getLogger().setLevel(logging.ERROR)  # the quantiser's "consider pre-processing" advice
    from mp_rbfn.service.core.sessions import CACHE_SLICE_ROWS, make_session

    queries = np.load(FIXTURE)["queries"].astype(np.float32)
    sizes = (50, 500) if args.quick else (50, 13000)
    model_path = folded_model_path()
    served = model_path.read_bytes()
    with tempfile.TemporaryDirectory() as tmp:
        fp32_path = Path(tmp) / "fp32.onnx"
        fp32_path.write_bytes(served)
        graphs = {FP32: served, "int8 dynamic, whole graph (quantize_dynamic)": dynamic_variant(fp32_path, Path(tmp))}
    folded = folded_arrays(served)
    if folded is not None:
        graphs |= hand_built(folded)
        graphs |= fast_variants(folded, str(common.manifest()["architecture"].get("kernel", "gaussian")))
    sessions = {name: make_session(g, common.SERVER_THREADS) for name, g in graphs.items()}

    def run(name: str, slice_rows: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
        session = sessions[name]

        def call(q: np.ndarray) -> np.ndarray:
            if slice_rows is None or len(q) <= slice_rows:
                out: np.ndarray = session.run([OUTPUT_NAME], {INPUT_NAME: q})[0]
                return out
            result = np.empty((len(q), N_NODES, len(STATE_ORDER)), np.float32)  # as LoadedModel.run: one output
            for i in range(0, len(q), slice_rows):
                result[i : i + slice_rows] = session.run([OUTPUT_NAME], {INPUT_NAME: q[i : i + slice_rows]})[0]
            return result

        return call

    reference = run(FP32)(queries)
    modes = [(n, None) for n in sizes] + [(sizes[-1], CACHE_SLICE_ROWS)]
    best: dict[tuple[str, int, int | None], float] = {}
    for n, rows in modes:
        q = common.queries(n, args.seed)
        calls: dict[str, Callable[[], object]] = {name: partial(run(name, rows), q) for name in sessions}
        for call in calls.values():
            call()  # warm-up
        rounds = args.rounds if n > 1000 else 20 * args.rounds
        best |= {(name, n, rows): t for name, t in interleaved_ms(calls, 3 if args.quick else rounds).items()}
    table_rows: list[list[str]] = []
    verdicts: list[str] = []
    for name in sessions:
        got = run(name)(queries)
        dpos = np.hypot(got[..., 0] - reference[..., 0], got[..., 1] - reference[..., 1]).mean(axis=1)
        dvel = np.abs(got[..., 2] - reference[..., 2]).mean()
        ratios = [best[name, n, rows] / best[FP32, n, rows] for n, rows in modes[-2:]]
        times = [common.fmt(best[name, n, rows], 3) for n, rows in modes]
        errors = [f"{dpos.mean():.4f}", f"{dpos.max():.3f}", f"{dvel:.4f}"]
        table_rows.append([name, *times, *(f"{r:.2f}x" for r in ratios), *errors])
        if name != FP32 and max(ratios) <= TARGET_RATIO and dpos.mean() <= TARGET_ADDED_M:
            verdicts.append(name)
    lines = common.header(argv, args.quick, ["onnxruntime"])
    lines += [
        f"Model `{model_path.relative_to(common.REPO)}`; {len(queries):,} off-grid queries for the "
        f"errors; ms per call (medians of calls timed round-robin over the variants, {common.SERVER_THREADS} threads); "
        f"*slices*: {sizes[-1]:,} queries in calls of {CACHE_SLICE_ROWS} rows, as the server runs them.",
        "",
    ]
    n_big = f"{sizes[-1]:,}"
    head = ["graph", *(f"{n:,} queries [ms]" for n in sizes), f"{n_big} in slices [ms]", "time / fp32",
            "time / fp32, slices", "added position, mean [m]", "added position, max [m]",
            "added velocity, mean [m/s]"]  # fmt: skip
    lines += common.table(head, table_rows)
    lines += [
        "",
        f"Target: a variant at <= {TARGET_RATIO}x fp32's time ({n_big} queries, in one call and in slices) and <= "
        f"{TARGET_ADDED_M} m added mean position error: "
        + (f"met by {'; '.join(verdicts)}." if verdicts else "**not met** by any variant."),
    ]
    return common.finish(args, "bench_quantisation", lines)


if __name__ == "__main__":
    sys.exit(main())
