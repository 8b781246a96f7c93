"""The exported graph against the floor: folded vs traced MP-RBFN graph vs the bare output-layer GEMM.

For one model (``--weights`` run directory or model.pt; default: random weights of the served model's
architecture, ``--latent`` to change its width; timing does not depend on the values), measured side by side
in blocks (every engine once per block, two blocks) at 1 and 2 intra-op threads, with the server's session
options (``make_session``):

- *traced*: the TorchScript exporter's graph (``export.traced_graph``, what ``models/mp-rbfn/1`` serves);
- *folded*: the five-kernel graph that ``mp-rbfn publish`` now exports (``export.folded_graph``);
- *folded, chunks of C*: the same graph run on C-query slices of the batch into one preallocated output, so
  that the [C, K] latent tensor stays in the L2 cache between its element-wise passes;
- *folded, as served*: the server's ``run_in_slices``: a one-thread session of the folded graph, its slices of at
  most ``CACHE_SLICE_ROWS`` queries shared by as many threads as the row's thread count (at least
  ``SPLIT_ROWS`` queries each);
- *gemm*: the floor, the output layer alone, [N, K] x [K, 155] float32: one ``Gemm`` node in onnxruntime
  (same library, same threads), ``torch.mm`` and numpy's ``matmul`` (the issue's baseline; OpenBLAS with its own
  threads, one per core, so only in the 2-thread rows).

Issue 15's target: folded <= 1.2x the bare GEMM at 13 000 queries, and 50 queries <= 0.10 ms. The verdict takes
the fastest of the GEMMs as the floor; the ratio to numpy's is printed beside it.

    .venv/bin/python benchmarks/bench_graph.py [--weights RUN] [--latent K] [--quick] [--write-docs]
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import common
import numpy as np

from mp_rbfn.kernel.contract import INPUT_NAME, N_NODES, OUTPUT_NAME, STATE_ORDER

OUT_FLOATS = N_NODES * len(STATE_ORDER)
CHUNKS = (256, 1024)
TARGET_RATIO, TARGET_50_MS = 1.2, 0.10


def chunked(session: Any, chunk: int, q: np.ndarray) -> np.ndarray:
    """``session`` on slices of ``chunk`` queries, written into one output array (no concatenation)."""
    out = np.empty((len(q), N_NODES, len(STATE_ORDER)), np.float32)
    for start in range(0, len(q), chunk):
        out[start : start + chunk] = session.run([OUTPUT_NAME], {INPUT_NAME: q[start : start + chunk]})[0]
    return out


def gemm_graph(latent: int) -> bytes:
    """One ONNX Gemm node, phi [N, K] x W [K, 155] + b: the output layer alone."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    weights = numpy_helper.from_array(rng.standard_normal((latent, OUT_FLOATS)).astype(np.float32), "W")
    bias = numpy_helper.from_array(np.zeros(OUT_FLOATS, np.float32), "b")
    graph = helper.make_graph(
        [helper.make_node("Gemm", ["phi", "W", "b"], ["out"])],
        "gemm",
        [helper.make_tensor_value_info("phi", TensorProto.FLOAT, ["N", latent])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["N", OUT_FLOATS])],
        [weights, bias],
    )
    return bytes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString())


def engines(model: Any, n: int, threads: int, seed: int) -> dict[str, Callable[[], object]]:
    import torch

    from mp_rbfn.service.core.sessions import make_session, run_in_slices
    from mp_rbfn.training.learning.export import folded_graph, traced_graph

    latent = model.config.latent
    q = common.queries(n, seed)
    phi = np.random.default_rng(seed).random((n, latent), dtype=np.float32)
    traced = make_session(traced_graph(model).SerializeToString(), threads)
    folded_bytes = folded_graph(model).SerializeToString()
    folded = make_session(folded_bytes, threads)
    served = make_session(folded_bytes, 1)
    gemm = make_session(gemm_graph(latent), threads)
    tphi, thead = torch.from_numpy(phi), torch.randn(latent, OUT_FLOATS)
    torch.set_num_threads(threads)
    calls: dict[str, Callable[[], object]] = {
        "traced": functools.partial(traced.run, [OUTPUT_NAME], {INPUT_NAME: q}),
        "folded": functools.partial(folded.run, [OUTPUT_NAME], {INPUT_NAME: q}),
    }
    for c in CHUNKS:
        if c < n:
            calls[f"folded, chunks of {c}"] = functools.partial(chunked, folded, c, q)
    calls["folded, as served"] = functools.partial(
        run_in_slices, served, OUTPUT_NAME, q, (N_NODES, len(STATE_ORDER)), threads
    )
    calls["gemm (ort)"] = functools.partial(gemm.run, ["out"], {"phi": phi})
    calls["gemm (torch.mm)"] = functools.partial(torch.mm, tphi, thead)
    if threads == common.SERVER_THREADS:  # numpy's OpenBLAS runs one thread per core whatever is asked here
        calls["gemm (numpy)"] = functools.partial(np.matmul, phi, thead.numpy())
    return calls


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_graph.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--weights", type=Path, help="a run directory or model.pt (default: random weights)")
    p.add_argument("--latent", type=int, help="latent units of the random-weight model (default: the served one's)")
    p.add_argument("--budget-s", type=float, default=1.5, help="seconds per engine, thread count and size")
    args = p.parse_args(argv)
    model, source = common.torch_model(args.weights, args.latent)
    sizes = (50, 1000) if args.quick else (50, 3500, 13000)
    budget, min_reps = (0.03, 3) if args.quick else (args.budget_s, 20)
    med: dict[tuple[str, int, int], float] = {}
    for n in sizes:
        for t in (1, 2):
            calls = engines(model, n, t, args.seed)
            parts: dict[str, list[np.ndarray]] = {k: [] for k in calls}
            for _ in range(2):  # blocks of every engine: load drift is shared
                for name, call in calls.items():
                    time.sleep(0.05)  # spinning intra-op threads go idle between engines
                    parts[name].append(common.repeat(call, budget / 2, min_reps, 5000))
            for name, x in parts.items():
                med[name, t, n] = common.median_ms(np.concatenate(x))
            common.log(f"  n={n} threads={t}: " + ", ".join(f"{k} {med[k, t, n]:.3f}" for k in calls))

    names = ["traced", "folded", *[f"folded, chunks of {c}" for c in CHUNKS], "folded, as served", "gemm (ort)",
             "gemm (torch.mm)", "gemm (numpy)"]  # fmt: skip
    lines = common.header(argv, args.quick, ["onnxruntime", "torch"])
    lines += [
        f"Model: {model.config.architecture}, {model.config.latent} latent units ({source}). ms per call (medians; "
        "ratios of medians measured in the same run; *best folded*: the fastest folded variant of the row).",
        "",
    ]
    head = [
        "trajectories",
        "threads",
        *names,
        "best folded / gemm (ort)",
        "best folded / gemm (torch)",
        "folded / traced",
    ]
    rows = []
    for n in sizes:
        for t in (1, 2):
            cell = {k: med.get((k, t, n), float("nan")) for k in names}
            best = np.nanmin([v for k, v in cell.items() if k.startswith("folded")])
            rows.append([f"{n:,}", t, *(common.fmt(cell[k], 3) for k in names),
                         f"{best / cell['gemm (ort)']:.2f}x", f"{best / cell['gemm (torch.mm)']:.2f}x",
                         f"{best / cell['traced']:.2f}x"])  # fmt: skip
    lines += common.table(head, rows)
    big, small, t = max(sizes), min(sizes), common.SERVER_THREADS
    served_big = med["folded, as served", t, big]
    floor = min(med[k, t, big] for k in ("gemm (ort)", "gemm (torch.mm)", "gemm (numpy)"))
    numpy_floor = med["gemm (numpy)", t, big]
    served_small = med["folded, as served", t, small]
    lines += [
        "",
        f"Target: folded, as served, {big:,} queries <= {TARGET_RATIO}x the bare GEMM ({t} threads, the fastest "
        "of the three): "
        f"{served_big / floor:.2f}x, "
        + ("met" if served_big / floor <= TARGET_RATIO else "**not met**")
        + f" (against numpy's: {served_big / numpy_floor:.2f}x).",
        f"Target: {small} queries (as served) <= {TARGET_50_MS} ms: {served_small:.3f} ms, "
        + ("met." if served_small <= TARGET_50_MS else "**not met**."),
    ]
    return common.finish(args, "bench_graph", lines)


if __name__ == "__main__":
    sys.exit(main())
