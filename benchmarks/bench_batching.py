"""Dynamic batching on vs off: throughput of 50-query requests at concurrency 1 / 8 / 32, REST raw and gRPC unary.

Two ``mp-rbfn serve --threads 2`` subprocesses on loopback, one with ``--batching`` (its defaults:
``--max-batch-queries 4096``, ``--max-queue-delay-ms 0``, one runner) and one with ``--no-batching`` (the shipped
default). Closed loop: *concurrency* workers each send their next request when the previous one is answered (REST
raw float32 both ways over ``httpx.AsyncClient``, one connection per worker; gRPC unary over one ``grpc.aio``
channel). Cells run A-B then B-A and are pooled; the ratio with/without batching is of the same run.

    .venv/bin/python benchmarks/bench_batching.py [--quick] [--write-docs]
"""

from __future__ import annotations

import asyncio
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import common
import numpy as np

from mp_rbfn.kernel.contract import N_NODES, STATE_ORDER

SMALL = 50


@dataclass
class Cell:
    """Pooled over the rounds of one (transport, concurrency, batching)."""

    seconds: float = 0.0
    latencies: list[float] = field(default_factory=list)  # s, requests completed inside the windows
    requests_all: int = 0  # including the warm-ups (CPU is per request of these)
    server_cpu_s: float = 0.0
    client_cpu_s: float = 0.0
    rows: float = 0.0
    ort_calls: float = 0.0

    @property
    def tps(self) -> float:
        return len(self.latencies) * SMALL / self.seconds


async def closed_loop(
    call: Callable[[], Awaitable[None]], concurrency: int, warmup_s: float, window_s: float
) -> tuple[list[float], int]:
    """Latencies of the requests completed inside the window after the warm-up, and the count of all requests."""
    loop = asyncio.get_running_loop()
    t0 = loop.time() + warmup_s
    t1 = t0 + window_s
    done: list[tuple[float, float]] = []

    async def worker() -> None:
        while loop.time() < t1:
            a = loop.time()
            await call()
            b = loop.time()
            done.append((b, b - a))

    await asyncio.gather(*(worker() for _ in range(concurrency)))
    return [lat for end, lat in done if t0 <= end <= t1], len(done)


async def rest_load(
    server: Any, q: np.ndarray, concurrency: int, warmup_s: float, window_s: float
) -> tuple[list[float], int]:
    import httpx

    body, floats = q.tobytes(), len(q) * N_NODES * len(STATE_ORDER)
    headers = {"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"}
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=server.http_url, limits=limits, timeout=60) as client:

        async def call() -> None:
            response = await client.post("/v1/trajectories", content=body, headers=headers)
            response.raise_for_status()
            np.frombuffer(response.content, dtype="<f4", count=floats)

        return await closed_loop(call, concurrency, warmup_s, window_s)


async def grpc_load(
    server: Any, q: np.ndarray, concurrency: int, warmup_s: float, window_s: float
) -> tuple[list[float], int]:
    import grpc

    from mp_rbfn.service.clients.grpc_client import channel_options, predict_request, trajectories_of
    from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2_grpc as mpgrpc

    request = predict_request(q)
    async with grpc.aio.insecure_channel(server.grpc_target, options=channel_options()) as channel:
        stub = mpgrpc.MotionPrimitivesStub(channel)

        async def call() -> None:
            trajectories_of(await stub.Predict(request, timeout=60), with_queries=False)

        return await closed_loop(call, concurrency, warmup_s, window_s)


LOADS = {"rest-binary": (rest_load, "rest"), "grpc-unary": (grpc_load, "grpc")}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_batching.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--window-s", type=float, default=2.5, help="measured seconds per cell and round")
    p.add_argument("--rounds", type=int, default=2, help="rounds per cell (A-B, B-A, ...)")
    args = p.parse_args(argv)
    concurrency = (1, 4) if args.quick else (1, 8, 32)
    window_s, warmup_s, rounds = (0.3, 0.1, 1) if args.quick else (args.window_s, 0.5, args.rounds)
    q = common.queries(SMALL, args.seed)
    cells: dict[tuple[str, int, bool], Cell] = {}
    with common.start_server("--batching") as on, common.start_server("--no-batching") as off:
        servers = {True: on, False: off}
        for name, (load, transport) in LOADS.items():
            for c in concurrency:
                for r in range(rounds):
                    for batching in (True, False) if r % 2 == 0 else (False, True):
                        cell = cells.setdefault((name, c, batching), Cell())
                        with common.ServerWindow(servers[batching], transport) as w:
                            latencies, total = asyncio.run(load(servers[batching], q, c, warmup_s, window_s))
                        cell.seconds += window_s
                        cell.latencies += latencies
                        cell.requests_all += total
                        cell.server_cpu_s += w.server_cpu_s
                        cell.client_cpu_s += w.client_cpu_s
                        cell.rows += w.rows
                        cell.ort_calls += w.ort_calls
                        common.log(f"  {name} c={c:2d} batching={'on ' if batching else 'off'}: "
                                   f"{len(latencies) * SMALL / window_s:10,.0f} traj/s")  # fmt: skip
                        time.sleep(0.1)

    def row(name: str, c: int, batching: bool) -> list[object]:
        x, other = cells[name, c, batching], cells[name, c, not batching]
        per = max(x.requests_all, 1)
        return [name, c, "on" if batching else "off", common.count(x.tps), common.count(x.tps / SMALL),
                common.fmt(common.pct(x.latencies, 50)), common.fmt(common.pct(x.latencies, 99)),
                f"{x.rows / x.ort_calls:.0f}" if x.ort_calls else "n/a", common.fmt(1e3 * x.server_cpu_s / per),
                common.fmt(1e3 * x.client_cpu_s / per), f"{x.tps / other.tps:.2f}x" if batching else ""]  # fmt: skip

    lines = common.header(argv, args.quick, ["grpc", "httpx", "uvicorn", "onnxruntime"])
    lines += [
        f"{SMALL}-query requests; {rounds} round(s) of {window_s:g} s per cell after {warmup_s:g} s warm-up. *per ort "
        "call*: mean queries per onnxruntime call (server `mprbfn_inference_batch_queries`); CPU: ms per request.",
        "",
    ]
    head = ["transport", "concurrency", "batching", "trajectories/s", "requests/s", "p50 ms", "p99 ms",
            "per ort call", "server CPU", "client CPU", "with/without batching"]  # fmt: skip
    lines += common.table(head, [row(n, c, b) for n in LOADS for c in concurrency for b in (True, False)])
    return common.finish(args, "bench_batching", lines)


if __name__ == "__main__":
    sys.exit(main())
