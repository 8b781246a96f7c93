"""Bare inference of the served model: onnxruntime against PyTorch eager and against the output-layer GEMM alone.

Same seeded queries, same thread counts, measured side by side in blocks (ort, torch, gemm, ort, torch, gemm):

- onnxruntime as the server runs it (``common.bare_session``: a one-thread session, its slices shared by 1 and 2
  threads);
- PyTorch eager (``torch.set_num_threads``, ``torch.inference_mode``, ``from_numpy`` in, ``.numpy()`` out) of
  ``runs/default/model.pt`` when present, else a same-shape model with random weights;
- the floor: the model's output layer alone, one float32 GEMM [N, K] x [K, 155] in PyTorch (K latent units);

plus the fixed cost of a 1-query call and onnxruntime's per-operator profile at the largest size.

    .venv/bin/python benchmarks/bench_inference.py [--quick] [--write-docs]
"""

from __future__ import annotations

import functools
import json
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import common
import numpy as np

from mp_rbfn.kernel.contract import INPUT_NAME, N_NODES, OUTPUT_NAME, STATE_ORDER

TORCH_WEIGHTS = common.REPO / "runs" / "default" / "model.pt"
PAPER_CPU_MS = {50: 0.10, 3500: 5.1, 13000: 31.4}  # paper Table IV, CPU, 16 cores
TARGET_MS = {50: 0.15, 13000: 30.0}  # ort median on 2 threads
OUT_FLOATS = N_NODES * len(STATE_ORDER)


def op_profile(onnx: bytes, q: np.ndarray, threads: int, runs: int) -> list[tuple[str, float]]:
    """Mean kernel ms per run by operator type (onnxruntime's profiler), largest first."""
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        options.enable_profiling, options.profile_file_prefix = True, str(Path(tmp) / "ort")
        session = ort.InferenceSession(onnx, sess_options=options, providers=["CPUExecutionProvider"])
        for _ in range(runs):
            session.run([OUTPUT_NAME], {INPUT_NAME: q})
        events = json.loads(Path(session.end_profiling()).read_text())
    per_op: dict[str, float] = {}
    for e in events:
        if e.get("cat") == "Node" and str(e.get("name", "")).endswith("_kernel_time"):
            op = e.get("args", {}).get("op_name", "?")
            per_op[op] = per_op.get(op, 0.0) + e["dur"] / 1e3 / runs
    return sorted(per_op.items(), key=lambda kv: -kv[1])


def torch_call(fn: Callable[[Any], Any], x: Any) -> np.ndarray:
    """``fn(x)`` under ``torch.inference_mode``, as numpy."""
    import torch

    with torch.inference_mode():
        out: np.ndarray = fn(x).numpy()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_inference.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--budget-s", type=float, default=2.0, help="seconds per engine, thread count and size")
    args = p.parse_args(argv)
    import torch

    sizes = (50, 1000) if args.quick else (50, 3500, 13000)
    budget, min_reps = (0.05, 3) if args.quick else (args.budget_s, 30)
    manifest = common.manifest()
    latent = int(manifest["architecture"]["latent"])
    model, weights = common.torch_model(TORCH_WEIGHTS if TORCH_WEIGHTS.exists() else None)
    head = torch.randn(latent, OUT_FLOATS)  # the output layer's shape; a GEMM's cost does not depend on values

    times: dict[tuple[str, int, int], np.ndarray] = {}
    for n in sizes:
        q = common.queries(n, args.seed)
        tq, z = torch.from_numpy(q), torch.randn(n, latent)
        for t in (1, 2):
            torch.set_num_threads(t)
            calls: dict[str, Callable[[], object]] = {
                "ort": functools.partial(common.bare_session(t), q),
                "torch": functools.partial(torch_call, model, tq),
                "gemm": functools.partial(torch_call, functools.partial(torch.mm, z), head),
            }
            parts: dict[str, list[np.ndarray]] = {k: [] for k in calls}
            for _ in range(2):  # blocks ort, torch, gemm, ort, torch, gemm: drift is shared
                for name, call in calls.items():
                    time.sleep(0.1)  # lets spinning intra-op threads go idle between engines
                    parts[name].append(common.repeat(call, budget / 2, min_reps, 5000))
            for name in calls:
                times[(name, t, n)] = np.concatenate(parts[name])
            common.log(
                f"  n={n} threads={t}: " + ", ".join(f"{k} {common.median_ms(times[k, t, n]):.3f} ms" for k in calls)
            )

    med = {key: common.median_ms(x) for key, x in times.items()}
    one = common.queries(1, args.seed)
    fixed = {t: common.median_ms(common.repeat(functools.partial(common.bare_session(t), one), budget, 50, 5000))
             for t in (1, 2)}  # fmt: skip
    big = max(sizes)
    runs = 3 if args.quick else 20
    profile = op_profile(common.onnx_bytes(), common.queries(big, args.seed), common.SERVER_THREADS, runs)

    def row(n: int, t: int) -> list[object]:
        ort, torch_ms, gemm = med["ort", t, n], med["torch", t, n], med["gemm", t, n]
        p90 = common.pct(times["ort", t, n], 90)
        return [
            f"{n:,}",
            t,
            common.fmt(ort, 3),
            common.fmt(p90, 3),
            common.fmt(torch_ms, 3),
            common.fmt(gemm, 3),
            f"{ort / torch_ms:.2f}x",
            f"{ort / gemm:.1f}x",
            common.count(n / (ort / 1e3)),
            PAPER_CPU_MS.get(n, "—"),
        ]

    lines = common.header(argv, args.quick, ["onnxruntime", "torch"])
    lines += [
        f"Model `{common.model_dir().relative_to(common.REPO)}/model.onnx` ({latent} latent units); "
        f"PyTorch: {weights}. ms per call (median; p90 of ort); *gemm*: the output layer alone. "
        "Ratios are of medians measured in the same run.",
        "",
    ]
    head_row = ["trajectories", "threads", "ort median", "ort p90", "torch median", "gemm median", "ort/torch",
                "ort/gemm", "ort trajectories/s", "paper (16 cores)"]  # fmt: skip
    lines += common.table(head_row, [row(n, t) for n in sizes for t in (1, 2)])
    total = sum(ms for _, ms in profile) or float("nan")
    lines += [
        "",
        "Fixed cost of a call (ort, 1 query): "
        + ", ".join(f"{fixed[t]:.3f} ms on {t} thread(s)" for t in (1, 2))
        + ".",
        f"onnxruntime's profile at {big:,} queries, {common.SERVER_THREADS} threads (mean kernel ms per run): "
        + ", ".join(f"{op} {ms:.2f} ({ms / total:.0%})" for op, ms in profile[:5])
        + f"; all kernels {total:.2f} ms.",
    ]
    for n, target in TARGET_MS.items():
        if n in sizes:
            got = med[("ort", common.SERVER_THREADS, n)]
            lines.append(f"Target: bare inference of {n:,} <= {target:g} ms on 2 threads: {got:.3f} ms, "
                         + ("met." if got <= target else "**not met**."))  # fmt: skip
    return common.finish(args, "bench_inference", lines)


if __name__ == "__main__":
    sys.exit(main())
