"""A fast variant by int8 quantisation: time and added error against the fp32 model, side by side.

onnxruntime's dynamic quantisation (``onnxruntime.quantization.quantize_dynamic``: int8 weights, activations
quantised per call to uint8; MatMulInteger / DynamicQuantizeLinear, which MLAS runs with AVX-512 VNNI / AMX
where the CPU has them) of the served model's graph, in three weight settings, against the fp32 graph:

- time of 13 000 and 50 queries at 2 intra-op threads (the server's session options), in alternating blocks;
- the added error on the off-grid test set's queries (``tests/fixtures/offgrid.npz``): mean and max of the
  position difference to the fp32 model's trajectories [m] (an upper bound of the added error against the
  OCP solutions), and the mean velocity difference [m/s].

Issue 15's target for a fast variant: time <= 0.6x fp32 at <= 0.01 m added mean position error.

    .venv/bin/python benchmarks/bench_quantisation.py [--quick] [--write-docs]
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import common
import numpy as np

from mp_rbfn.kernel.contract import INPUT_NAME, OUTPUT_NAME

FIXTURE = common.REPO / "tests" / "fixtures" / "offgrid.npz"
TARGET_RATIO, TARGET_ADDED_M = 0.6, 0.01


def variants(fp32: Path, out_dir: Path) -> dict[str, bytes]:
    """The quantised graphs by name; the quantiser's own failures are reported as missing variants."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    settings = {
        "int8 weights per tensor": {"weight_type": QuantType.QInt8},
        "int8 weights per channel": {"weight_type": QuantType.QInt8, "per_channel": True},
        "uint8 weights per channel": {"weight_type": QuantType.QUInt8, "per_channel": True},
    }
    graphs: dict[str, bytes] = {}
    for name, kw in settings.items():
        path = out_dir / f"{len(graphs)}.onnx"
        quantize_dynamic(str(fp32), str(path), op_types_to_quantize=["Gemm", "MatMul"], **kw)
        graphs[name] = path.read_bytes()
    return graphs


def timed(run: Callable[[np.ndarray], np.ndarray], q: np.ndarray, reps: int) -> float:
    """Median ms of ``reps`` calls of ``run(q)``."""
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        run(q)
        out.append(time.perf_counter() - t0)
    return float(np.median(out)) * 1e3


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_quantisation.py", (__doc__ or "").split("\n")[0])
    args = p.parse_args(argv)
    import logging

    logging.getLogger().setLevel(logging.ERROR)  # the quantiser's "consider pre-processing" advice
    from mp_rbfn.service.core.sessions import make_session

    queries = np.load(FIXTURE)["queries"].astype(np.float32)
    sizes, reps = ((50, 500), 3) if args.quick else ((50, 13000), 15)
    with tempfile.TemporaryDirectory() as tmp:
        fp32_path = Path(tmp) / "fp32.onnx"
        fp32_path.write_bytes(common.onnx_bytes())
        graphs = {"fp32 (served)": common.onnx_bytes(), **variants(fp32_path, Path(tmp))}
    sessions = {name: make_session(g, common.SERVER_THREADS) for name, g in graphs.items()}

    def run(name: str) -> Callable[[np.ndarray], np.ndarray]:
        session = sessions[name]
        return lambda q: session.run([OUTPUT_NAME], {INPUT_NAME: q})[0]

    reference = run("fp32 (served)")(queries)
    ms: dict[tuple[str, int], list[float]] = {}
    for n in sizes:
        q = common.queries(n, args.seed)
        for name in sessions:
            run(name)(q)  # warm-up
        for _ in range(2):  # blocks: fp32, variants, fp32, variants
            for name in sessions:
                ms.setdefault((name, n), []).append(timed(run(name), q, reps if n > 1000 else 20 * reps))
    rows, verdicts = [], []
    for name in sessions:
        got = run(name)(queries)
        dpos = np.hypot(got[..., 0] - reference[..., 0], got[..., 1] - reference[..., 1]).mean(axis=1)
        dvel = np.abs(got[..., 2] - reference[..., 2]).mean()
        times = [min(ms[name, n]) for n in sizes]
        ratio = times[-1] / min(ms["fp32 (served)", sizes[-1]])
        rows.append([name, *(common.fmt(t, 3) for t in times), f"{ratio:.2f}x", f"{dpos.mean():.4f}",
                     f"{dpos.max():.3f}", f"{dvel:.4f}"])  # fmt: skip
        if name != "fp32 (served)":
            verdicts.append(ratio <= TARGET_RATIO and dpos.mean() <= TARGET_ADDED_M)
    lines = common.header(argv, args.quick, ["onnxruntime"])
    lines += [
        f"Model `{common.model_dir().relative_to(common.REPO)}/model.onnx`; {len(queries):,} off-grid queries for the "
        f"errors; ms per call (best of two block medians, {common.SERVER_THREADS} threads).",
        "",
    ]
    head = ["graph", *(f"{n:,} queries [ms]" for n in sizes), "time / fp32", "added position, mean [m]",
            "added position, max [m]", "added velocity, mean [m/s]"]  # fmt: skip
    lines += common.table(head, rows)
    lines += [
        "",
        f"Target: a variant at <= {TARGET_RATIO}x fp32's time and <= {TARGET_ADDED_M} m added mean position error: "
        + ("met." if any(verdicts) else "**not met** by any variant."),
    ]
    return common.finish(args, "bench_quantisation", lines)


if __name__ == "__main__":
    sys.exit(main())
