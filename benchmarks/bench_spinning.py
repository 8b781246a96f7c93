"""onnxruntime thread spinning: latency and CPU of small calls spaced like a server's requests, spinning on vs off.

Two 2-thread sessions with the server's options (``make_session``), one with onnxruntime's default
``session.intra_op.allow_spinning=1`` and one with ``0``; 50-query calls made 5 ms apart (a server answering a
request every few ms), alternated in blocks. Reports the call's p50 and the process CPU time per call.

    .venv/bin/python benchmarks/bench_spinning.py [--quick] [--write-docs]
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import Any

import common
import numpy as np

from mp_rbfn.kernel.contract import INPUT_NAME, OUTPUT_NAME

GAP_S = 0.005
SPIN_KEY = "session.intra_op.allow_spinning"


def session(allow: bool) -> Any:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = common.SERVER_THREADS, 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry(SPIN_KEY, "1" if allow else "0")
    return ort.InferenceSession(common.onnx_bytes(), sess_options=options, providers=["CPUExecutionProvider"])


def spaced_calls(sess: Any, q: np.ndarray, calls: int) -> tuple[list[float], float]:
    """(durations in s, process CPU s) of ``calls`` calls made GAP_S apart."""
    for _ in range(5):
        sess.run([OUTPUT_NAME], {INPUT_NAME: q})
    runs: list[float] = []
    cpu0 = time.process_time()
    for _ in range(calls):
        start = time.perf_counter()
        sess.run([OUTPUT_NAME], {INPUT_NAME: q})
        runs.append(time.perf_counter() - start)
        time.sleep(GAP_S)
    return runs, time.process_time() - cpu0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_spinning.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--calls", type=int, default=100, help="calls per block (two blocks per setting)")
    args = p.parse_args(argv)
    calls = 20 if args.quick else args.calls
    q = common.queries(50, args.seed)
    sessions = {True: session(True), False: session(False)}
    runs: dict[bool, list[float]] = {True: [], False: []}
    cpu: dict[bool, float] = {True: 0.0, False: 0.0}
    for order in ((True, False), (False, True)):  # A-B then B-A
        for allow in order:
            r, c = spaced_calls(sessions[allow], q, calls)
            runs[allow] += r
            cpu[allow] += c
            time.sleep(0.2)
    per_call = {k: 1e3 * cpu[k] / len(runs[k]) for k in runs}
    lines = common.header(argv, args.quick, ["onnxruntime"])
    lines += common.table(
        [f"`{SPIN_KEY}`", "call p50 ms", "process CPU ms per call"],
        [
            [
                f"{int(k)}" + (" (default, the server's)" if k else ""),
                common.fmt(common.median_ms(runs[k]), 3),
                common.fmt(per_call[k]),
            ]
            for k in (True, False)
        ],
    )
    lines += [
        "",
        f"Spinning on / off: call p50 {common.median_ms(runs[True]) / common.median_ms(runs[False]):.2f}x, CPU per "
        f"call {per_call[True] / per_call[False]:.1f}x ({common.SERVER_THREADS}-thread sessions, 50-query calls "
        f"{GAP_S * 1e3:g} ms apart, {len(runs[True])} calls each).",
    ]
    return common.finish(args, "bench_spinning", lines)


if __name__ == "__main__":
    sys.exit(main())
