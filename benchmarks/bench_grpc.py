"""gRPC end-to-end latency (unary and one bidirectional stream) and sustained throughput over one stream.

One ``mp-rbfn serve --threads 2`` subprocess (shipped defaults, no batching) on loopback. Sequential requests from
this process through ``GrpcClient.predict`` (unary) and one ``GrpcClient.stream()`` session, each split into the
server's own time and CPU, beside bare onnxruntime on the same queries and the protocol's round-trip floors; then
large requests back to back over one stream (trajectories/s) against bare onnxruntime's rate in the same run.

    .venv/bin/python benchmarks/bench_grpc.py [--quick] [--write-docs]
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable, Sequence

import common
import numpy as np

TARGET_RATIO = 1.3  # gRPC round trip of 13 000 <= 1.3x bare inference (issue 15; it was 2x before)
TARGET_STREAM_TPS = 100_000.0  # trajectories/s sustained over one stream


def alternated(a: Callable[[], object], b: Callable[[], object], rounds: int) -> tuple[np.ndarray, np.ndarray]:
    """Seconds of ``a()`` and of ``b()``, called in turn ``rounds`` times: both under the same load."""
    ta, tb = np.empty(rounds), np.empty(rounds)
    for i in range(rounds):
        start = time.perf_counter()
        a()
        ta[i] = time.perf_counter() - start
        start = time.perf_counter()
        b()
        tb[i] = time.perf_counter() - start
    return ta, tb


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_grpc.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--budget-s", type=float, default=3.0, help="seconds of requests per call type and size")
    p.add_argument("--stream-s", type=float, default=5.0, help="seconds of the sustained stream")
    p.add_argument("--rounds", type=int, default=20, help="rounds of the largest request alternated with bare ort")
    args = p.parse_args(argv)
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from mp_rbfn.service.clients.grpc_client import GrpcClient

    sizes = (50, 1000) if args.quick else (50, 3500, 13000)
    budget, stream_s = (0.1, 0.3) if args.quick else (args.budget_s, args.stream_s)
    big = max(sizes)
    bare = common.bare_session()
    rows: list[list[object]] = []
    ratio_big: dict[str, float] = {}
    worst = 0.0
    with (
        common.start_server() as server,
        GrpcClient(server.grpc_target, timeout_s=120) as client,
        client.stream() as stream,
    ):
        calls: dict[str, Callable[[np.ndarray], np.ndarray]] = {
            "grpc-unary": lambda q: client.predict(q).trajectories,
            "grpc-stream": lambda q: stream.predict(q).trajectories,
        }
        for n in sizes:
            q = common.queries(n, args.seed)
            reference = bare(q)
            bare_s = common.repeat(functools.partial(bare, q), budget / 2, 3, 5000)
            for name, call in calls.items():
                worst = max(worst, float(np.abs(call(q) - reference).max()))
                row, _ = common.e2e_row(server, "grpc", name, functools.partial(call, q), bare_s, budget)
                rows.append(row)
        one = common.queries(1, args.seed)
        with grpc.insecure_channel(server.grpc_target) as channel:
            check = functools.partial(health_pb2_grpc.HealthStub(channel).Check, health_pb2.HealthCheckRequest())
            floors = {"health Check": common.floor_ms(check, budget)}
        floors["grpc-unary, 1 query"] = common.floor_ms(functools.partial(client.predict, one), budget)
        floors["grpc-stream, 1 query"] = common.floor_ms(functools.partial(stream.predict, one), budget)

        q = common.queries(big, args.seed)
        # The target's ratio with both sides under the same load (the machine's load changes within seconds): each
        # request of the largest size followed by bare onnxruntime on the same queries.
        rounds = 3 if args.quick else args.rounds
        side_by_side = {name: alternated(functools.partial(call, q), functools.partial(bare, q), rounds)
                        for name, call in calls.items()}  # fmt: skip
        for _ in range(3):
            stream.predict(q)
        with common.ServerWindow(server, "grpc") as w:
            rtt: list[float] = []
            start = time.perf_counter()
            while time.perf_counter() - start < stream_s:
                a = time.perf_counter()
                stream.predict(q)
                rtt.append(time.perf_counter() - a)
            seconds = time.perf_counter() - start
    tps = len(rtt) * big / seconds
    bare_tps = big / (common.median_ms(common.repeat(functools.partial(bare, q), budget, 3, 5000)) / 1e3)
    lines = common.header(argv, args.quick, ["grpc", "google.protobuf", "onnxruntime"])
    lines += [common.E2E_NOTE, f"Server: `mp-rbfn serve --threads {common.SERVER_THREADS}` (defaults).", ""]
    lines += common.table(common.E2E_HEAD, rows)
    lines += [
        "",
        "Round-trip floors (p50 ms): " + "; ".join(f"{k} {common.fmt(v)}" for k, v in floors.items()) + ".",
        f"Max abs difference of every answer to bare onnxruntime: {worst:.1e}.",
        "",
        f"Sustained: {big:,}-query requests back to back over one `GrpcClient.stream()` session for {seconds:.1f} s:",
        "",
    ]
    lines += common.table(
        ["figure", "value"],
        [
            ["requests", len(rtt)],
            ["trajectories/s", common.count(tps)],
            ["round trip p50 / p99 ms", f"{common.fmt(common.pct(rtt, 50))} / {common.fmt(common.pct(rtt, 99))}"],
            ["server core / of which inference, mean ms", f"{common.fmt(w.core_ms)} / {common.fmt(w.inference_ms)}"],
            [
                "server / client CPU per request, ms",
                f"{common.fmt(1e3 * w.server_cpu_s / len(rtt))} / {common.fmt(1e3 * w.client_cpu_s / len(rtt))}",
            ],
            [f"bare ort ({common.SERVER_THREADS} threads), same run", f"{common.count(bare_tps)} trajectories/s"],
            ["stream / bare ort", f"{tps / bare_tps:.2f}x"],
        ],
    )
    alternated_rows = []
    for name, (rtt_s, bare_s) in side_by_side.items():
        ratio = common.median_ms(rtt_s) / common.median_ms(bare_s)
        ratio_big[name] = ratio
        alternated_rows.append([
            name, rounds, common.fmt(common.median_ms(rtt_s)), common.fmt(common.median_ms(bare_s)), f"{ratio:.2f}x",
            f"{float(np.median(rtt_s / bare_s)):.2f}x",
        ])  # fmt: skip
    lines += [
        "",
        f"Side by side: each {big:,}-query request followed by bare onnxruntime on the same queries in this process "
        f"({common.SERVER_THREADS} threads), so both see the same load:",
        "",
    ]
    lines += common.table(
        ["transport", "rounds", "round trip p50 ms", "bare ort p50 ms", "p50 / bare", "median of per-round ratios"],
        alternated_rows,
    )
    lines += [
        "",
        f"Target: gRPC round trip of {big:,} <= {TARGET_RATIO:g}x bare inference (side by side): "
        + ", ".join(f"{k} {r:.2f}x ({'met' if r <= TARGET_RATIO else '**not met**'})" for k, r in ratio_big.items())
        + f". Target: >= {TARGET_STREAM_TPS:,.0f} trajectories/s over one stream: {tps:,.0f} /s "
        + ("(met)." if tps >= TARGET_STREAM_TPS else "(**not met**)."),
    ]
    return common.finish(args, "bench_grpc", lines)


if __name__ == "__main__":
    sys.exit(main())
